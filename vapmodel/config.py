"""Run configuration: nested dataclasses filled from a YAML file plus ``--set key=value`` overrides.

Packaged configs live in ``vapmodel/configs/<name>.yaml`` (``tiny``, ``talknet``,
``whisper_flamingo_small``, ``cpc_resnet`` and the paper profiles ``paper_*``);
``load_config`` accepts such a name or a path, and ``backbone=NAME`` (``--backbone``)
starts from that backbone's packaged config. Every run writes its resolved config next to
its checkpoints so a checkpoint can be rebuilt without the file it came from.

Reading, overrides and checks are :mod:`vapdata.settings`' (shared with `vapdata build`):
unknown keys, a value outside its declared range, NaN, a YAML syntax error, an empty file
or a duplicate key are ConfigErrors naming the file or ``--set`` and the key,
never silently ignored.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vapdata.constants import FRAME_HZ
from vapdata.errors import ConfigError
from vapdata.settings import (
    Sources,
    build_settings,
    check_settings,
    digest,
    plain,
    read_yaml,
    setting,
)
from vapmodel.backbone_names import BACKBONES, BATCHNORM_MODES, unknown_option

CONFIG_DIR = Path(__file__).parent / "configs"
DEFAULT_CONFIG = "talknet"
MODALITIES = ("av", "audio", "video")
FINETUNE_MODES = ("lora", "frozen", "full")
# Lightning's precision names, and auto (train.precision_for picks one for the machine).
PRECISIONS = ("auto", "32-true", "32", "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64-true")
# The packaged config each backbone name stands for (``--backbone NAME``).
BACKBONE_CONFIGS = {"talknet": "talknet", "whisper_flamingo": "whisper_flamingo_small", "cpc_resnet": "cpc_resnet"}
# Settings that belong to a backbone: taken from its packaged config when a config written
# for another backbone is moved to it (``--config tiny --backbone cpc_resnet``).
BACKBONE_SETTINGS = {"model": ("finetune", "lora_r", "lora_alpha"), "data": ("batch_size",)}
SHARED_BACKBONE_OPTIONS = ("size",)  # backbone options every factory takes (tiny or base)


@dataclass
class BackboneConfig:
    """Which backbone to build and the options passed to ``build_backbone(name, **options)``."""

    name: str = setting("talknet", choices=BACKBONES)
    options: dict[str, Any] = field(default_factory=dict)  # checked by the backbone's factory


@dataclass
class ModelConfig:
    """The layers MM-VAP adds on top of the backbone, and the ablation switches."""

    dim: int = setting(256, ge=1)  # width of the inter-speaker stage (backbone output is projected to it)
    layers: int = setting(3, ge=1)
    heads: int = setting(4, ge=1)
    ffn_mult: int = setting(4, ge=1)
    dropout: float = setting(0.1, ge=0, lt=1)
    context_limit_s: float = setting(10.0, gt=0)  # attention sees at most this much past (ALiBi + hard limit)
    causal: bool = True  # False reproduces the paper's non-causal setting (reported as such)
    modality: str = setting("av", choices=MODALITIES)  # av | audio (faces blanked) | video (audio silenced)
    finetune: str = setting("lora", choices=FINETUNE_MODES)  # lora | frozen | full (how the backbone is trained)
    lora_r: int | None = setting(None, ge=1)  # None: the backbone's default
    lora_alpha: int | None = setting(None, ge=1)


@dataclass
class LossConfig:
    """L = L_VA + L_VAP + mu · L_sem."""

    mu: float = setting(0.1, ge=0)
    semantic: bool = True  # False: the "no L_sem" ablation


@dataclass
class DataConfig:
    """Windows, selection and loader settings."""

    frame_hz: int = setting(FRAME_HZ, ge=1)  # must equal the shards' rate
    context_s: float = setting(10.0, gt=0)  # model input per window
    future_s: float = setting(2.0, ge=0)  # extra VA after the context for the labels of its last frames
    stride_s: float = setting(0.5, gt=0)
    bin_times: tuple[float, ...] = setting((0.2, 0.4, 0.6, 0.8), gt=0)
    batch_size: int = setting(8, ge=1)
    num_workers: int = setting(2, ge=0)
    shuffle_buffer: int = setting(256, ge=0)  # 0 or 1: no shuffling
    swap_prob: float = setting(0.5, ge=0, le=1)  # speaker-swap augmentation (audio, faces, masks and VA together)
    corpora: list[str] = field(default_factory=list)  # empty: every corpus in the index
    languages: list[str] = field(default_factory=list)  # empty: every language
    fold: int = setting(0, ge=0)
    feature_cache: str | None = None  # `vapmodel cache --out` folder: frozen-frontend features (vapmodel.cache)


@dataclass
class TrainConfig:
    """Optimiser, schedule and trainer settings."""

    epochs: int = setting(8, ge=1)
    lr: float = setting(1e-4, gt=0)
    weight_decay: float = setting(0.01, ge=0)
    warmup_frac: float = setting(0.05, ge=0, lt=1)
    grad_clip: float = setting(1.0, ge=0)  # 0: no clipping
    patience: int = setting(3, ge=0)  # early stopping on validation loss (epochs)
    precision: str = setting("auto", choices=PRECISIONS)  # auto: bf16-mixed on GPUs with bf16, 16-mixed on others, 32 on CPU
    seed: int = setting(0, ge=0)
    val_events: bool = True  # session-level event metrics at each validation
    log_every_n_steps: int = setting(10, ge=1)
    max_steps_per_epoch: int = setting(0, ge=0)  # 0: a full pass over the training windows
    checkpoint_every_n_steps: int = setting(500, ge=0)  # resume points between validations; 0: none


@dataclass
class EvalConfig:
    """Session-level sliding inference."""

    step_s: float = setting(0.5, gt=0)  # frames predicted per window; each frame sees >= context - step of past
    batch_size: int = setting(16, ge=1)
    lookahead_s: float = setting(0.5, ge=0)  # non-causal models: every frame sees exactly this much future (ours)
    balance_seed: int = setting(0, ge=0)  # seed of the balanced protocol's subsampling


@dataclass
class Config:
    """Everything a run needs; ``to_dict``/``from_dict`` round-trip through YAML."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """The config of a mapping (a run's config.yaml): types, ranges and cross-checks enforced."""
        config = build_settings(cls, data)
        validate(config)
        return config

    def fingerprint(self) -> str:
        """Hash of every setting: equal for configs that train the same run."""
        return digest(self.to_dict())


def packaged_configs() -> list[str]:
    """Names of the configs shipped in ``vapmodel/configs``."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A packaged config name (``tiny``) or a YAML path -> the file to read."""
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    packaged = CONFIG_DIR / f"{name_or_path}.yaml"
    if packaged.is_file():
        return packaged
    raise ConfigError(
        f"no config {str(name_or_path)!r}: pass a YAML file or one of {', '.join(packaged_configs())}"
    )


def load_config(
    name_or_path: str | Path | None = None, overrides: list[str] | tuple = (), backbone: str | None = None
) -> Config:
    """Config from a packaged name or file, then ``key=value`` overrides.

    Without a name: ``backbone``'s packaged config (:data:`BACKBONE_CONFIGS`), else the
    paper's TalkNet. A named config written for another backbone than ``backbone`` is
    moved to it (:func:`for_backbone`).
    """
    if backbone is not None and backbone not in BACKBONE_CONFIGS:
        raise ConfigError(f"unknown backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")
    path = resolve_config_path(name_or_path or (BACKBONE_CONFIGS[backbone] if backbone else DEFAULT_CONFIG))
    data = read_yaml(path)
    if backbone is not None:
        data = for_backbone(data, backbone)
    sources = Sources(path)
    for override in overrides:
        sources.override(data, override)
    return sources.build(lambda: Config.from_dict(data))


def read_config_file(name_or_path: str | Path) -> dict[str, Any]:
    """The mapping of sections in a packaged or user config file (strict: :func:`read_yaml`)."""
    return read_yaml(resolve_config_path(name_or_path))


def for_backbone(data: dict[str, Any], backbone: str) -> dict[str, Any]:
    """Config ``data`` with ``backbone`` as its backbone.

    A config written for another backbone keeps its other settings, but the backbone's
    options (except ``size``), fine-tuning mode, LoRA r/alpha and batch size come from
    ``backbone``'s packaged config: another backbone's checkpoint keys or LoRA rank
    would be wrong for it.
    """
    section = data.get("backbone") or {}
    if section.get("name", BackboneConfig.name) == backbone:
        return data
    packaged = read_config_file(BACKBONE_CONFIGS[backbone])
    moved = copy.deepcopy(data)
    shared = {k: v for k, v in (section.get("options") or {}).items() if k in SHARED_BACKBONE_OPTIONS}
    options = (packaged.get("backbone") or {}).get("options") or {}
    moved["backbone"] = {"name": backbone, "options": {**options, **shared}}
    for name, keys in BACKBONE_SETTINGS.items():
        target = moved.setdefault(name, {})
        source = packaged.get(name) or {}
        for key in keys:
            target.pop(key, None)
            if key in source:
                target[key] = source[key]
    return moved


def validate(config: Config) -> None:
    """Every value in its range (:func:`~vapdata.settings.check_settings`), then the checks
    between settings: values that would only fail later, deep inside training."""
    check_settings(config)
    check_backbone_options(config.backbone)
    m, d, e = config.model, config.data, config.eval
    checks = [
        (m.dim % m.heads == 0, "model.dim/model.heads", "model.dim must be a multiple of model.heads"),
        (d.future_s >= sum(d.bin_times) - 1e-9, "data.future_s/data.bin_times",
         "data.future_s must cover the projection window (sum of data.bin_times)"),
        (e.step_s < d.context_s, "eval.step_s/data.context_s", "eval.step_s must be in (0, data.context_s)"),
        (e.lookahead_s < d.context_s, "eval.lookahead_s/data.context_s",
         "eval.lookahead_s must be in [0, data.context_s)"),
    ]
    for ok, key, message in checks:
        if not ok:
            raise ConfigError(message, key=key)


def check_backbone_options(backbone: BackboneConfig) -> None:
    """A :class:`ConfigError` for an option the backbone does not take, or a bad ``batchnorm``."""
    options = backbone.options
    if (unknown := unknown_option(backbone.name, options)) is not None:
        key, message = unknown
        raise ConfigError(message, key=f"backbone.options.{key}")
    if "batchnorm" in options and options["batchnorm"] not in BATCHNORM_MODES:
        raise ConfigError(f"choose one of {', '.join(BATCHNORM_MODES)}, not {options['batchnorm']!r}",
                          key="backbone.options.batchnorm")  # fmt: skip


def require_pretrained_weights(config: Config) -> None:
    """A :class:`ConfigError` when a full-size backbone is to be adapted (``frozen`` or
    ``lora``) but none of its checkpoint options is set: its "pretrained" layers would be
    random weights that never train, a run that looks normal and learns from noise."""
    options = config.backbone.options
    if config.model.finetune == "full" or options.get("size") == "tiny":
        return
    keys = [key for key in options if key.endswith("checkpoint")]
    if keys and not any(options[key] for key in keys):
        raise ConfigError(
            f"backbone {config.backbone.name} is adapted with finetune '{config.model.finetune}' but has no "
            f"pretrained weights: set --set backbone.options.{keys[0]}=PATH (docs/backbones.md says where to "
            "get them), or --set model.finetune=full to train it from scratch"
        )
