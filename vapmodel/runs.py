"""Run directories: session selection, provenance, weights, and loading a trained run.

A run directory holds::

    RUN/config.yaml          the resolved config (rebuilds the model without the original file)
    RUN/run.json             shards, fold, selection, sessions, causal flag, tool versions
    RUN/build_config.json    a copy of the shards' build config (face detector and crop preset)
    RUN/best.safetensors     weights with the lowest validation loss
    RUN/last.safetensors     weights after the latest validation
    RUN/checkpoints/*.ckpt   Lightning state (optimizer, schedule, loops) for --resume
    RUN/train_done.json      written when training finished (epochs, steps, best validation loss)
    RUN/logs/                CSV and TensorBoard logs (one version_N per start or resume)

Training (:mod:`vapmodel.train`) writes it, evaluation (:mod:`vapmodel.evaluate`) and the
commands read it; this module sits below both so neither imports the other to find a run.
Our own weights are safetensors only: loading a run never unpickles anything.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
import platform
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from vapdata.build.config import BuildConfig, BuildConfigFile
from vapdata.constants import BUILD_CONFIG_NAME
from vapdata.errors import InputError
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import IndexEntry, face_lookahead_of, read_index
from vapdata.records import Record, RecordError
from vapdata.splits import load_splits, sessions_for
from vapmodel.backbones.base import Backbone
from vapmodel.config import Config, ConfigError
from vapmodel.model import MMVAP, build_model

log = logging.getLogger(__name__)

CONFIG_FILE = "config.yaml"
INFO_FILE = "run.json"
RUN_FILES = (CONFIG_FILE, INFO_FILE)
MODEL_WEIGHTS = "model.safetensors"  # a model folder (vapmodel.model_folder): its one set of weights
MODEL_INFO = "model.json"  # ... and its provenance (the run's run.json under "run")
DONE_FILE = "train_done.json"  # written when training finished (cv uses it to resume fold by fold)
LAST_CHECKPOINT = Path("checkpoints") / "last.ckpt"


class SelectionError(InputError, ValueError):
    """The split/fold/corpus/language selection is empty or the shards lack what it needs."""


class RunError(InputError, ValueError):
    """A run directory or weight file that cannot be used; the message names the file and the fix."""


def select_sessions(
    shards_dir: Path, split: str, fold: int, corpora: list[str] = (), languages: list[str] = ()
) -> list[IndexEntry]:
    """Index entries of ``split`` in ``fold`` of ``splits.json`` (``split="all"``: every
    indexed session, splits.json not needed), kept to the corpora and languages."""
    entries = read_index(shards_dir)
    if split != "all":
        ids = set(sessions_for(load_splits(shards_dir), split, fold))
        entries = [e for e in entries if e.id in ids]
    entries = [
        e for e in entries
        if (not corpora or e.corpus in corpora) and (not languages or e.language in languages)
    ]
    return sorted(entries, key=lambda e: e.id)


def shards_frame_hz(shards_dir: Path) -> float:
    """The frame rate of a shard directory: that of its sessions' chunk layouts (one rate)."""
    rates = sorted({e.chunk_layout.frame_hz for e in read_index(shards_dir)})
    if len(rates) != 1:
        found = f"sessions at {', '.join(map(str, rates))} Hz" if rates else "no sessions"
        raise SelectionError(f"{shards_dir} has {found}: a run needs shards of one frame rate")
    return float(rates[0])


def check_shards(config: Config, shards_dir: Path) -> int:
    """Check that the shards fit the run's config; return their face look-ahead in frames.

    A :class:`ConfigError` unless ``data.frame_hz`` is the shards' frame rate. A causal model
    on shards whose face crops looked ahead (``vapdata build --face-lookahead N``, or format-1
    shards) is allowed but warned about: its inputs at frame t then depend on later video.
    """
    rate = shards_frame_hz(shards_dir)
    if abs(rate - config.data.frame_hz) > 0.05:
        raise ConfigError(
            f"data.frame_hz is {config.data.frame_hz} but the shards in {shards_dir} run at {rate:g} Hz; "
            f"set --set data.frame_hz={rate:g} or rebuild the shards"
        )
    lookahead = face_lookahead_of(shards_dir)
    if lookahead and config.model.causal:
        log.warning(
            "%s: face crops were built with %d frames of look-ahead, so this causal model sees "
            "later video through its inputs; rebuild with --face-lookahead 0 for causal crops",
            shards_dir, lookahead,
        )
    return lookahead


def tool_versions() -> dict[str, str]:
    """Versions of this toolkit and the libraries a checkpoint depends on."""
    import lightning
    import peft

    from vapdata import __version__

    return {
        "mmvap": __version__, "torch": torch.__version__, "lightning": lightning.__version__,
        "peft": peft.__version__, "python": platform.python_version(),
    }


def eval_step_frames(config: Config) -> int:
    """Frames predicted per evaluation window (``eval.step_s`` at the data's frame rate)."""
    return max(1, int(round(config.eval.step_s * config.data.frame_hz)))


@dataclass(frozen=True)
class RunInfo(Record):
    """``run.json``: what a run was trained on and with (read back by evaluation, streaming
    and model folders). Runs written before the file had a version (0) hold the same fields."""

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = 1
    READABLE: ClassVar[tuple[int, ...]] = (0, 1)
    MISSING_VERSION: ClassVar[int] = 0
    UPGRADE_HINT: ClassVar[str] = "the run directory is damaged or from another tool: train it again"

    shards: str | None  # the shard directory, resolved (None: a run not trained on shards)
    causal: bool
    fold: int = 0
    selection: dict[str, list[str]] = field(default_factory=lambda: {"corpora": [], "languages": []})
    sessions: dict[str, list[str]] = field(default_factory=lambda: {"train": [], "val": []})
    train_windows: int = 0
    parameters: dict[str, int] = field(default_factory=dict)  # total, trainable
    versions: dict[str, str] = field(default_factory=dict)  # tool_versions() at training time
    created: str = ""  # ISO time stamp
    format_version: int = 1


@dataclass(frozen=True)
class LiveSettings(Record):
    """What live use of a model must match: the rates, and its build's face detector, crop
    preset and face look-ahead (None: the run had no build config)."""

    frame_hz: int
    sample_rate: int
    detector: str | None
    detector_options: dict[str, Any]
    crop: str | None
    face_lookahead_frames: int | None


@dataclass(frozen=True)
class ModelFolderInfo(Record):
    """``model.json`` of a model folder (`vapmodel export --format hf`, :mod:`vapmodel.model_folder`)."""

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = 1
    UPGRADE_HINT: ClassVar[str] = "export the model folder again with `vapmodel export --format hf`"

    weights: str  # which weights of the run it holds: best or last
    source_run: str  # the run directory it was exported from, resolved
    exported: str  # ISO time stamp
    versions: dict[str, str]  # tool_versions() at export time
    live: LiveSettings
    run: RunInfo  # the run's run.json
    format_version: int = 1


def write_run_files(run_dir: Path, config: Config, info: RunInfo, shards_dir: Path | None = None) -> None:
    """config.yaml and run.json of a new run (``info`` plus tool versions and a time stamp),
    and a copy of the shards' build_config.json: a run copied to a robot keeps the face
    detector and crop preset its inputs were made with (``StreamingPredictor.from_run``)."""
    info = replace(info, versions=tool_versions(), created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    write_json_file(run_dir / INFO_FILE, info.to_dict())
    atomic_write_bytes(run_dir / CONFIG_FILE, yaml.safe_dump(config.to_dict(), sort_keys=False).encode())
    build_config = Path(shards_dir) / BUILD_CONFIG_NAME if shards_dir is not None else None
    if build_config is not None and build_config.is_file():
        atomic_write_bytes(run_dir / BUILD_CONFIG_NAME, build_config.read_bytes())


def run_build_config(run_dir: Path, info: RunInfo) -> BuildConfig | None:
    """The build settings of a run's inputs: the build_config.json copied beside the run, else
    the one of the shards it was trained on; None if neither is there."""
    candidates = [Path(run_dir) / BUILD_CONFIG_NAME]
    if info.shards:
        candidates.append(Path(info.shards) / BUILD_CONFIG_NAME)
    for path in candidates:
        if path.is_file():
            return BuildConfigFile.read(path).config
    return None


def write_json_file(path: Path, data: dict[str, Any]) -> None:
    """A small JSON file of a run directory, written atomically."""
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())


def read_run_info(run_dir: Path) -> RunInfo:
    """run.json of a run directory (RunError naming it when missing or malformed)."""
    path = Path(run_dir) / INFO_FILE
    if not path.is_file():
        raise RunError(f"{path} not found: {run_dir} is not a run directory of `vapmodel train`")
    try:
        return RunInfo.read(path)
    except RecordError as error:
        raise RunError(str(error)) from None


def resume_checkpoint(run_dir: Path) -> Path | None:
    """The resume point of a run to continue (``checkpoints/last.ckpt``, checked readable), or
    None for a run stopped before its first one: it starts again from the beginning, with a note.

    A resume point still being written when the run was killed (``last.ckpt.partial``) is removed.
    """
    run_dir = Path(run_dir)
    ckpt = run_dir / LAST_CHECKPOINT
    partial_checkpoint(ckpt).unlink(missing_ok=True)
    if not ckpt.is_file():
        log.warning("%s has no checkpoint yet (it stopped before its first resume point): "
                    "starting the run again from the beginning", run_dir)  # fmt: skip
        return None
    log.info("%s: resuming at step %d", run_dir, checkpoint_step(ckpt))
    return ckpt


def partial_checkpoint(ckpt: Path) -> Path:
    """Where a resume point is written before it is renamed to ``ckpt`` (vapmodel.resume)."""
    return Path(ckpt).with_name(Path(ckpt).name + ".partial")


def checkpoint_step(ckpt: Path) -> int:
    """Optimizer steps a Lightning checkpoint has taken (its documented ``global_step``).

    Read with ``weights_only=True``: tensors and plain containers only, never code; memory-mapped,
    so the weights and optimizer state that `trainer.fit` loads next are not read for it.
    """
    try:
        return int(torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)["global_step"])
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, KeyError, TypeError, ValueError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise RunError(
            f"{ckpt} is not a Lightning checkpoint of this toolkit ({first}); delete it, and "
            f"`vapmodel train --resume {ckpt.parent.parent}` starts the run again from the beginning"
        ) from None


def tensors_sha256(tensors: Iterable[tuple[str, torch.Tensor]]) -> str:
    """sha256 of named tensors (names, shapes, dtypes and bytes): the same whichever file or
    folder they were loaded from (bfloat16 included)."""
    digest = hashlib.sha256()
    for name, tensor in tensors:
        value = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tuple(value.shape)}:{value.dtype}".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_weights(model: MMVAP, path: Path) -> None:
    """Weights as safetensors (with the causal flag in its metadata), written atomically."""
    state = {name: tensor.detach().contiguous() for name, tensor in model.state_dict().items()}
    atomic_write_bytes(path, save(state, metadata={"causal": str(model.causal)}))


def load_weights(model: MMVAP, path: Path) -> None:
    """Load safetensors weights strictly; a corrupt or mismatched file is a :class:`RunError`."""
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise RunError(f"{path} is not a readable safetensors file ({error}); retrain or copy it again") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[0].rstrip(":. ")
        raise RunError(
            f"{path} does not fit the model of its config.yaml ({first}); it belongs to another run or config"
        ) from None


def load_run(run_dir: Path, weights: str = "best", backbone: Backbone | None = None) -> tuple[MMVAP, Config, RunInfo]:
    """Model (eval mode), config and run.json of a run directory (``weights`` best or last) or
    of a model folder (`vapmodel export --format hf`: its weights, and the run.json it keeps)."""
    run_dir = Path(run_dir)
    path = weights_file(run_dir, weights)
    if is_model_folder(run_dir):
        info = _model_folder_run_info(run_dir, weights)
    else:
        missing = [name for name in (*RUN_FILES, path.name) if not (run_dir / name).is_file()]
        if missing:
            raise RunError(f"{run_dir} is not a finished run directory: missing {', '.join(missing)} "
                           "(nor a model folder of `vapmodel export --format hf`)")
        info = read_run_info(run_dir)
    config = Config.from_dict(yaml.safe_load((run_dir / CONFIG_FILE).read_text()))
    model = build_model(config, backbone)
    load_weights(model, path)
    return model.eval(), config, info


def weights_file(run_dir: Path, weights: str) -> Path:
    """The weights file :func:`load_run` reads: a run's best/last, or a model folder's one set."""
    return run_dir / MODEL_WEIGHTS if is_model_folder(run_dir) else run_dir / f"{weights}.safetensors"


def is_model_folder(path: Path) -> bool:
    """Whether ``path`` is a model folder written by `vapmodel export --format hf`."""
    return all((Path(path) / name).is_file() for name in (MODEL_WEIGHTS, MODEL_INFO, CONFIG_FILE))


def _model_folder_run_info(folder: Path, weights: str) -> RunInfo:
    """The run.json a model folder recorded; says so when ``weights`` is not the exported set."""
    info = read_model_folder_info(folder)
    if weights != info.weights:
        log.warning("%s holds the %s weights of its run only (not %s)", folder, info.weights, weights)
    return info.run


def read_model_folder_info(folder: Path) -> ModelFolderInfo:
    """model.json of a model folder (RunError naming it when missing or malformed)."""
    try:
        return ModelFolderInfo.read(Path(folder) / MODEL_INFO)
    except RecordError as error:
        raise RunError(str(error)) from None
