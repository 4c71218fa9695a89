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

import json
import logging
import platform
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from vapdata.constants import BUILD_CONFIG_NAME
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import IndexEntry, face_lookahead_of, read_index
from vapdata.splits import load_splits, sessions_for
from vapmodel.backbones.base import Backbone
from vapmodel.config import Config, ConfigError
from vapmodel.data import layout_from_build_config
from vapmodel.model import MMVAP, build_model

log = logging.getLogger(__name__)

CONFIG_FILE = "config.yaml"
INFO_FILE = "run.json"
RUN_FILES = (CONFIG_FILE, INFO_FILE)
DONE_FILE = "train_done.json"  # written when training finished (cv uses it to resume fold by fold)
LAST_CHECKPOINT = Path("checkpoints") / "last.ckpt"


class SelectionError(ValueError):
    """The split/fold/corpus/language selection is empty or the shards lack what it needs."""


class RunError(ValueError):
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


def shard_urls(shards_dir: Path, entries: list[IndexEntry]) -> list[str]:
    """Paths of every shard of the sessions, in session order."""
    return [str(Path(shards_dir) / shard.name) for e in entries for shard in e.shards]


def shards_frame_hz(shards_dir: Path) -> float:
    """The frame rate of a shard directory: its build_config.json layout, else the index's
    frames per second of audio-visual time."""
    if (Path(shards_dir) / BUILD_CONFIG_NAME).is_file():
        return float(layout_from_build_config(shards_dir).frame_hz)
    entries = [e for e in read_index(shards_dir) if e.duration_s > 0]
    if not entries:
        raise SelectionError(f"{shards_dir} has no sessions with a duration: rebuild its index with `vapdata index`")
    return round(sum(e.n_frames for e in entries) / sum(e.duration_s for e in entries), 1)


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


def write_run_files(run_dir: Path, config: Config, info: dict[str, Any], shards_dir: Path | None = None) -> None:
    """config.yaml and run.json of a new run (``info`` plus tool versions and a time stamp),
    and a copy of the shards' build_config.json: a run copied to a robot keeps the face
    detector and crop preset its inputs were made with (``StreamingPredictor.from_run``)."""
    info = {**info, "versions": tool_versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    write_json_file(run_dir / INFO_FILE, info)
    atomic_write_bytes(run_dir / CONFIG_FILE, yaml.safe_dump(config.to_dict(), sort_keys=False).encode())
    build_config = Path(shards_dir) / BUILD_CONFIG_NAME if shards_dir is not None else None
    if build_config is not None and build_config.is_file():
        atomic_write_bytes(run_dir / BUILD_CONFIG_NAME, build_config.read_bytes())


def write_json_file(path: Path, data: dict[str, Any]) -> None:
    """A small JSON file of a run directory, written atomically."""
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())


def read_run_info(run_dir: Path) -> dict[str, Any]:
    """run.json of a run directory."""
    path = Path(run_dir) / INFO_FILE
    if not path.is_file():
        raise RunError(f"{path} not found: {run_dir} is not a run directory of `vapmodel train`")
    return json.loads(path.read_text())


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


def load_run(run_dir: Path, weights: str = "best", backbone: Backbone | None = None) -> tuple[MMVAP, Config, dict]:
    """Model (eval mode), config and run.json of a run directory; ``weights`` best or last."""
    run_dir = Path(run_dir)
    missing = [name for name in (*RUN_FILES, f"{weights}.safetensors") if not (run_dir / name).is_file()]
    if missing:
        raise RunError(f"{run_dir} is not a finished run directory: missing {', '.join(missing)}")
    config = Config.from_dict(yaml.safe_load((run_dir / CONFIG_FILE).read_text()))
    model = build_model(config, backbone)
    load_weights(model, run_dir / f"{weights}.safetensors")
    return model.eval(), config, read_run_info(run_dir)
