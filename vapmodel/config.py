"""Run configuration: nested dataclasses filled from a YAML file plus ``--set key=value`` overrides.

Packaged configs live in ``vapmodel/configs/<name>.yaml`` (``tiny``, ``talknet``,
``whisper_flamingo_small``, ``cpc_resnet`` and the paper profiles ``paper_*``);
``load_config`` accepts such a name or a path, and ``backbone=NAME`` (``--backbone``)
starts from that backbone's packaged config. Every run writes its resolved config next to its checkpoints so a checkpoint can be
rebuilt without the file it came from. Unknown keys are errors, never silently ignored.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vapdata.constants import FRAME_HZ
from vapmodel.backbone_names import BACKBONES

CONFIG_DIR = Path(__file__).parent / "configs"
DEFAULT_CONFIG = "talknet"
MODALITIES = ("av", "audio", "video")
FINETUNE_MODES = ("lora", "frozen", "full")
# The packaged config each backbone name stands for (``--backbone NAME``).
BACKBONE_CONFIGS = {"talknet": "talknet", "whisper_flamingo": "whisper_flamingo_small", "cpc_resnet": "cpc_resnet"}
# Settings that belong to a backbone: taken from its packaged config when a config written
# for another backbone is moved to it (``--config tiny --backbone cpc_resnet``).
BACKBONE_SETTINGS = {"model": ("finetune", "lora_r", "lora_alpha"), "data": ("batch_size",)}
SHARED_BACKBONE_OPTIONS = ("size",)  # backbone options every factory takes (tiny or base)


class ConfigError(ValueError):
    """A config file or override that does not fit the schema; the message says which key."""


@dataclass
class BackboneConfig:
    """Which backbone to build and the options passed to ``build_backbone(name, **options)``."""

    name: str = "talknet"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class ModelConfig:
    """The layers MM-VAP adds on top of the backbone, and the ablation switches."""

    dim: int = 256  # width of the inter-speaker stage (backbone output is projected to it)
    layers: int = 3
    heads: int = 4
    ffn_mult: int = 4
    dropout: float = 0.1
    context_limit_s: float = 10.0  # attention sees at most this much past (ALiBi + hard limit)
    causal: bool = True  # False reproduces the paper's non-causal setting (reported as such)
    modality: str = "av"  # av | audio (faces blanked) | video (audio silenced)
    finetune: str = "lora"  # lora | frozen | full (how the backbone is trained)
    lora_r: int | None = None  # None: the backbone's default
    lora_alpha: int | None = None


@dataclass
class LossConfig:
    """L = L_VA + L_VAP + mu · L_sem."""

    mu: float = 0.1
    semantic: bool = True  # False: the "no L_sem" ablation


@dataclass
class DataConfig:
    """Windows, selection and loader settings."""

    frame_hz: int = FRAME_HZ  # must equal the shards' rate
    context_s: float = 10.0  # model input per window
    future_s: float = 2.0  # extra VA after the context for the labels of its last frames
    stride_s: float = 0.5
    bin_times: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
    batch_size: int = 8
    num_workers: int = 2
    shuffle_buffer: int = 256
    swap_prob: float = 0.5  # speaker-swap augmentation (audio, faces, masks and VA together)
    corpora: list[str] = field(default_factory=list)  # empty: every corpus in the index
    languages: list[str] = field(default_factory=list)  # empty: every language
    fold: int = 0
    feature_cache: str | None = None  # `vapmodel cache --out` folder: frozen-frontend features (vapmodel.cache)


@dataclass
class TrainConfig:
    """Optimiser, schedule and trainer settings."""

    epochs: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_frac: float = 0.05
    grad_clip: float = 1.0
    patience: int = 3  # early stopping on validation loss (epochs)
    precision: str = "auto"  # auto: bf16-mixed on GPUs with bf16, 16-mixed on others, 32 on CPU
    seed: int = 0
    val_events: bool = True  # session-level event metrics at each validation
    log_every_n_steps: int = 10
    max_steps_per_epoch: int = 0  # 0: a full pass over the training windows


@dataclass
class EvalConfig:
    """Session-level sliding inference."""

    step_s: float = 0.5  # frames predicted per window; each frame sees >= context - step of past
    batch_size: int = 16
    lookahead_s: float = 0.5  # non-causal models: every frame sees exactly this much future (ours)
    balance_seed: int = 0  # seed of the balanced protocol's subsampling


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
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        config = _build(cls, data, "")
        validate(config)
        return config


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
    default = BACKBONE_CONFIGS[backbone] if backbone else DEFAULT_CONFIG
    data = read_config_file(name_or_path or default)
    if backbone is not None:
        data = for_backbone(data, backbone)
    for override in overrides:
        apply_override(data, override)
    return Config.from_dict(data)


def read_config_file(name_or_path: str | Path) -> dict[str, Any]:
    """The mapping of sections in a packaged or user config file."""
    path = resolve_config_path(name_or_path)
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping of sections, got {type(data).__name__}")
    return data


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


def apply_override(data: dict[str, Any], override: str) -> None:
    """Set ``section.key=value`` in a config mapping; the value is parsed as YAML (1e-4, [en,fr], true)."""
    key, sep, text = override.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {override!r} must look like section.key=value, e.g. train.lr=3e-4")
    parts = key.strip().split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {override!r}: {part!r} is not a section")
    node[parts[-1]] = yaml.safe_load(text) if text.strip() else None


def validate(config: Config) -> None:
    """Reject values that would only fail later, deep inside training."""
    checks = [
        (config.model.modality in MODALITIES, f"model.modality must be one of {MODALITIES}"),
        (config.model.finetune in FINETUNE_MODES, f"model.finetune must be one of {FINETUNE_MODES}"),
        (config.model.dim % config.model.heads == 0, "model.dim must be a multiple of model.heads"),
        (config.model.context_limit_s > 0, "model.context_limit_s must be > 0"),
        (config.data.context_s > 0 and config.data.stride_s > 0, "data.context_s and data.stride_s must be > 0"),
        (config.data.future_s >= sum(config.data.bin_times) - 1e-9, "data.future_s must cover the projection window (sum of data.bin_times)"),
        (config.data.batch_size >= 1, "data.batch_size must be >= 1"),
        (0.0 <= config.data.swap_prob <= 1.0, "data.swap_prob must be in [0, 1]"),
        (config.train.epochs >= 1, "train.epochs must be >= 1"),
        (config.eval.step_s > 0 and config.eval.step_s < config.data.context_s, "eval.step_s must be in (0, data.context_s)"),
        (0 <= config.eval.lookahead_s < config.data.context_s, "eval.lookahead_s must be in [0, data.context_s)"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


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


def _build(cls: type, data: Any, where: str) -> Any:
    """Instantiate dataclass ``cls`` from a mapping, recursing into nested dataclasses."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'} must be a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(where + k for k in unknown)}; known: {', '.join(where + k for k in fields)}"
        )
    values = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, f"{where}{name}.")
        else:
            values[name] = _coerce(value, default, f"{where}{name}")
    return cls(**values)


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Match the type of the default (int -> float allowed, lists -> tuples where needed)."""
    if value is None or default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, float) and not isinstance(value, bool):
        return _number(value, key)  # YAML 1.1 reads 3e-4 as a string
    if isinstance(default, tuple | list):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        return type(default)(value)
    if not isinstance(value, type(default)):
        raise ConfigError(f"{key} must be {type(default).__name__}, got {value!r}")
    return value


def _number(value: Any, key: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be a number, got {value!r}") from None


def _plain(value: Any) -> Any:
    """Tuples -> lists so that YAML dumps stay plain."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
