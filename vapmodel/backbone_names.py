"""Names of the backbones `build_backbone` knows and the options each takes, in a torch-free
module so CLI help and config checks stay fast."""

from __future__ import annotations

BACKBONES = ("talknet", "whisper_flamingo", "cpc_resnet")

# How BatchNorm behaves in training (vapmodel.backbones.base.Backbone.batchnorm).
BATCHNORM_MODES = ("frozen", "batch")

# The keyword options of each backbone's factory (`backbone.options` of a run config),
# besides `size` and `causal`; tests/test_config.py checks them against the factories.
BACKBONE_OPTIONS: dict[str, tuple[str, ...]] = {
    "talknet": ("checkpoint", "batchnorm"),
    "whisper_flamingo": (
        "whisper_size", "avhubert_size", "fusion_layers", "dim",
        "whisper_checkpoint", "avhubert_checkpoint", "flamingo_checkpoint", "crop",
    ),  # fmt: skip
    "cpc_resnet": ("cpc_checkpoint", "r3d_checkpoint", "batchnorm"),
}
COMMON_OPTIONS = ("size", "causal")


def unknown_option(name: str, options: dict) -> tuple[str, str] | None:
    """The first key of ``options`` that backbone ``name`` does not take and the sentence
    saying so, or None."""
    known = (*COMMON_OPTIONS, *BACKBONE_OPTIONS.get(name, ()))
    key = next((key for key in options if key not in known), None)
    return None if key is None else (key, f"backbone {name} has no option {key!r}; it takes {', '.join(known)}")


def training_setting(batchnorm: str | None) -> str:
    """Whether training passes with this ``backbone.options.batchnorm`` were causal, in words
    (recorded in a run's reports, its model card and the live hello)."""
    if batchnorm == "batch":
        return ("trained with batch-statistics BatchNorm (backbone.options.batchnorm: batch): a training "
                "pass normalised each frame with statistics that include later frames and other windows; "
                "inference uses the running statistics")
    return CAUSAL_TRAINING


CAUSAL_TRAINING = "causal training"
