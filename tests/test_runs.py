"""Run directories: selection, weights round trip, one-line errors, no code run from a checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import OVERRIDES, write_split_shards, write_test_shards

from vapmodel.cli import main
from vapmodel.config import ConfigError, load_config
from vapmodel.model import build_model
from vapmodel.runs import (
    LAST_CHECKPOINT,
    RunError,
    RunInfo,
    check_shards,
    checkpoint_step,
    load_run,
    read_run_info,
    save_weights,
    select_sessions,
    shards_frame_hz,
    write_run_files,
)
from vapmodel.train import RunData

SESSIONS = {"synth/s0": (25 * 9, "en"), "synth/s1": (25 * 9, "fr"), "other/s2": (25 * 9, "en")}


class PlantedCode:
    """Unpickling this creates ``marker``: what an attacker's checkpoint would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_split_shards(tmp_path_factory.mktemp("shards"), SESSIONS, n_folds=1)


@pytest.fixture()
def run_dir(tmp_path: Path, shards: Path) -> Path:
    """A run directory written by the runs API (config, run.json, best/last weights)."""
    config = load_config("tiny", OVERRIDES)
    model = build_model(config)
    run = tmp_path / "run"
    write_run_files(run, config, RunInfo(shards=str(shards), causal=model.causal))
    for name in ("best", "last"):
        save_weights(model, run / f"{name}.safetensors")
    return run


def test_split_all_selects_every_session_kept_to_the_corpus(shards: Path) -> None:
    assert [e.id for e in select_sessions(shards, "all", 0)] == sorted(SESSIONS)
    assert [e.id for e in select_sessions(shards, "all", 0, corpora=["synth"])] == ["synth/s0", "synth/s1"]


def test_weights_round_trip_through_load_run(run_dir: Path) -> None:
    model, config, info = load_run(run_dir)
    again = build_model(config)
    again.load_state_dict(model.state_dict())
    assert info.causal is True and not model.training and "torch" in info.versions


def test_run_json_is_read_as_a_typed_record(run_dir: Path) -> None:
    path = run_dir / "run.json"
    assert read_run_info(run_dir).format_version == 1 and read_run_info(run_dir).shards
    data = json.loads(path.read_text())
    path.write_text(json.dumps({k: v for k, v in data.items() if k != "format_version"}))
    assert read_run_info(run_dir).format_version == 0  # a run from before run.json had a version
    path.write_text(json.dumps({k: v for k, v in data.items() if k != "causal"}))
    with pytest.raises(RunError, match=f"{path}: missing causal"):
        read_run_info(run_dir)


def test_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(RunError, match="not a finished run directory: missing config.yaml"):
        load_run(tmp_path)


def test_corrupt_or_mismatched_weights_name_the_file(run_dir: Path) -> None:
    weights = run_dir / "best.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(RunError, match=r"best\.safetensors is not a readable safetensors file"):
        load_run(run_dir)
    other = build_model(load_config("tiny", [*OVERRIDES, "model.dim=32"]))
    save_weights(other, weights)
    with pytest.raises(RunError, match=r"best\.safetensors does not fit the model of its config\.yaml"):
        load_run(run_dir)


def test_resume_never_runs_code_planted_in_the_checkpoint(run_dir: Path, shards: Path, tmp_path: Path, capsys) -> None:
    marker = tmp_path / "planted_code_ran"
    ckpt = run_dir / LAST_CHECKPOINT
    ckpt.parent.mkdir(parents=True)
    torch.save({"loops": PlantedCode(marker)}, ckpt)
    with pytest.raises(RunError, match="last.ckpt is not a Lightning checkpoint"):
        checkpoint_step(ckpt)
    assert main(["train", "--resume", str(run_dir), "--shards", str(shards), "--no-progress"]) == 2
    assert not marker.exists()
    assert "last.ckpt is not a Lightning checkpoint" in capsys.readouterr().err


def test_plot_on_a_non_run_or_shards_without_index_is_a_one_line_error(run_dir: Path, shards: Path, tmp_path: Path, capsys) -> None:
    assert main(["plot", "--checkpoint", str(tmp_path), "--shards", str(shards), "--session", "synth/s0"]) == 2
    assert "is not a finished run directory" in capsys.readouterr().err
    assert main(["plot", "--checkpoint", str(run_dir), "--shards", str(tmp_path), "--session", "synth/s0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no index.jsonl" in err and len(err.splitlines()) == 1


def test_a_frame_rate_that_is_not_the_shards_is_a_clear_error(shards: Path, tmp_path: Path) -> None:
    config = load_config("tiny", [*OVERRIDES, "data.frame_hz=50"])
    with pytest.raises(ConfigError, match="data.frame_hz is 50 but the shards in .* run at 25 Hz"):
        check_shards(config, shards)
    with pytest.raises(ConfigError, match="data.frame_hz is 50"):
        RunData.from_config(shards, config)
    index_only = tmp_path / "index_only"
    write_test_shards(index_only, {"synth/x": (25 * 9, "en")})
    (index_only / "build_config.json").unlink()
    assert shards_frame_hz(index_only) == 25  # from the index's frames per second


def test_causal_models_are_warned_about_face_look_ahead(shards: Path, tmp_path: Path, caplog) -> None:
    config = load_config("tiny", OVERRIDES)
    with caplog.at_level("WARNING", logger="vapmodel.runs"):
        assert check_shards(config, shards) == 0
    assert not caplog.records
    looked_ahead = tmp_path / "looked_ahead"
    write_test_shards(looked_ahead, {"synth/x": (25 * 9, "en")}, face_lookahead=6)
    with caplog.at_level("WARNING", logger="vapmodel.runs"):
        assert check_shards(config, looked_ahead) == 6
    assert "6 frames of look-ahead" in caplog.text
    caplog.clear()
    non_causal = load_config("tiny", [*OVERRIDES, "model.causal=false"])
    with caplog.at_level("WARNING", logger="vapmodel.runs"):
        check_shards(non_causal, looked_ahead)
    assert not caplog.records


def test_a_run_keeps_a_copy_of_its_shards_build_config(shards: Path, tmp_path: Path) -> None:
    config = load_config("tiny", OVERRIDES)
    write_run_files(tmp_path / "run", config, RunInfo(shards=str(shards), causal=True), shards)
    assert (tmp_path / "run" / "build_config.json").read_bytes() == (shards / "build_config.json").read_bytes()


def test_cross_corpus_evaluation_scores_every_session_of_other_shards(run_dir: Path, shards: Path, tmp_path: Path) -> None:
    other = tmp_path / "edr"
    write_test_shards(other, {"edr/a": (25 * 9, "ja"), "edr/b": (25 * 9, "en"), "haru/c": (25 * 9, "ja")})
    out = tmp_path / "edr.json"
    base = ["evaluate", "--checkpoint", str(run_dir), "--shards", str(other), "--out", str(out), "--no-progress"]
    assert main(base) == 2  # a split of other shards needs their splits.json
    assert main([*base, "--split", "all"]) == 0
    meta = json.loads(out.read_text())["meta"]
    assert meta["sessions"] == ["edr/a", "edr/b", "haru/c"] and meta["selection"]["run_selection"] is False
    assert meta["tuned_on"]["shards"] == str(shards.resolve())  # thresholds from the run's own validation
    assert main([*base, "--split", "all", "--corpus", "edr", "--languages", "ja", "--no-tune"]) == 0
    meta = json.loads(out.read_text())["meta"]
    assert meta["sessions"] == ["edr/a"] and meta["tuned_on"] is None
