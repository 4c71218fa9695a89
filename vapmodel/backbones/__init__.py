"""Pretrained audio-visual backbones behind one interface (see :class:`base.Backbone`).

:func:`build_backbone` is the one place that maps a config's ``backbone`` name, size and
checkpoint paths to a module; backbone modules are imported only when asked for.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from vapmodel.backbone_names import BACKBONES, unknown_option
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.checkpoints import torchscript_allowed

SIZES = ("tiny", "base")


def _talknet(size: str, causal: bool, checkpoint: str | None = None, batchnorm: str = "frozen") -> Backbone:
    from vapmodel.backbones.talknet import TalkNet, TalkNetConfig

    if checkpoint:
        backbone = TalkNet.from_pretrained(checkpoint, causal=causal)
        backbone.set_batchnorm(batchnorm)
        return backbone
    config = TalkNetConfig.tiny() if size == "tiny" else TalkNetConfig()
    return TalkNet(config, causal=causal, batchnorm=batchnorm)


def _cpc_resnet(
    size: str,
    causal: bool,
    cpc_checkpoint: str | None = None,
    r3d_checkpoint: str | None = None,
    batchnorm: str = "frozen",
) -> Backbone:
    from vapmodel.backbones.cpc_resnet import CPCResNet, CPCResNetConfig

    config = CPCResNetConfig.tiny(causal) if size == "tiny" else CPCResNetConfig(causal=causal)
    backbone = CPCResNet.from_pretrained(cpc_checkpoint, r3d_checkpoint, config=config)
    backbone.set_batchnorm(batchnorm)
    return backbone


def _whisper_flamingo(size: str, causal: bool, **options) -> Backbone:
    from vapmodel.backbones.whisper_flamingo import build_whisper_flamingo

    return build_whisper_flamingo(size=size, causal=causal, **options)


_FACTORIES: dict[str, Callable[..., Backbone]] = {
    "talknet": _talknet,
    "whisper_flamingo": _whisper_flamingo,
    "cpc_resnet": _cpc_resnet,
}


def build_backbone(
    name: str, size: str = "base", causal: bool = True, allow_torchscript: bool = False, **options
) -> Backbone:
    """The backbone called ``name`` ("talknet", "whisper_flamingo", "cpc_resnet").

    ``size="tiny"`` gives the test-sized random network; checkpoint paths in ``options``
    (``checkpoint`` for TalkNet; ``cpc_checkpoint``/``r3d_checkpoint`` for the baseline;
    see :func:`vapmodel.backbones.whisper_flamingo.build_whisper_flamingo`) load pretrained
    weights strictly. Paths that do not exist raise ``FileNotFoundError`` naming them.
    TorchScript checkpoints hold code and are refused unless ``allow_torchscript`` is true.
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
    if (unknown := unknown_option(name, options)) is not None:
        raise ValueError(unknown[1])
    for key, value in options.items():
        if key.endswith("checkpoint") and value and not Path(value).exists():
            raise FileNotFoundError(f"{key} {value!r} does not exist")
    with torchscript_allowed(allow_torchscript):
        return _FACTORIES[name](size, causal, **options)


__all__ = ["BACKBONES", "SIZES", "Backbone", "build_backbone"]
