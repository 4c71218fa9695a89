"""Fault suite, configuration: a bad setting of `vapmodel train` or `vapdata build` (out of
range, NaN, unknown, a broken, empty or ambiguous YAML file) is one line naming the file or
``--set`` and the key, exit 2, and nothing created (docs/reliability.md, "Configuration")."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import one_line_error

from vapdata.cli import main as vapdata_main
from vapmodel.cli import main as vapmodel_main

# name: (file text, what the one-line error must say), for `vapmodel train --config` ...
TRAIN_FILES = {
    "syntax": ("train:\n  lr: [0.1\n", ["syntax.yaml:3", "not valid YAML"]),
    "empty": ("# nothing here\n", ["empty.yaml is empty"]),
    "duplicate": ("train:\n  lr: 0.1\n  lr: 0.2\n", ["duplicate.yaml:3", "duplicate key 'lr'", "line 2"]),
    "range": ("train:\n  lr: -1\n", ["range.yaml: train.lr must be > 0"]),
    "list": ("- 1\n- 2\n", ["list.yaml must hold a mapping"]),
}
# ... and for `vapdata build --config`.
BUILD_FILES = {
    "syntax": ("face_crf: [18\n", ["syntax.yaml:2", "not valid YAML"]),
    "empty": ("", ["empty.yaml is empty"]),
    "duplicate": ("face_crf: 18\nface_crf: 20\n", ["duplicate.yaml:2", "duplicate key 'face_crf'", "line 1"]),
    "range": ("chunk_s: 16\nface_lookahead: -2\n", ["range.yaml: face_lookahead must be >= 0, got -2"]),
    "list": ("- 1\n", ["list.yaml must hold a mapping"]),
}


@pytest.fixture()
def shards(tmp_path: Path) -> Path:
    folder = tmp_path / "shards"
    folder.mkdir()
    (folder / "index.jsonl").write_text("")
    (folder / "splits.json").write_text("{}")
    return folder


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("train.lr=-1", "--set train.lr=-1: train.lr must be > 0, got -1"),
        ("train.lr=nan", "--set train.lr=nan: train.lr must be a finite number"),
        ("train.lr=.inf", "train.lr must be a finite number"),
        ("model.dim=0", "--set model.dim=0: model.dim must be >= 1, got 0"),
        ("model.dropout=1.5", "model.dropout must be in [0, 1)"),
        ("data.bin_times=[0.2,-0.2]", "data.bin_times must be > 0"),
        ("model.heads=true", "model.heads must be int"),
        ("train.lr=true", "train.lr must be a number"),
        ("model.heads=3", "--set model.heads=3: model.dim must be a multiple of model.heads"),
        ("train.lrr=1", "unknown key(s) train.lrr; known: train.epochs, train.lr"),
    ],
)
def test_train_refuses_bad_values_before_creating_anything(
    override: str, expected: str, shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    code = vapmodel_main(["train", "--shards", str(shards), "--config", "tiny", "--set", override, "--out", str(run)])
    assert code == 2
    assert expected in one_line_error(capsys)
    assert not run.exists()


@pytest.mark.parametrize("name", sorted(TRAIN_FILES))
def test_train_names_the_faulty_config_file(
    name: str, shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text, expected = TRAIN_FILES[name]
    config = tmp_path / f"{name}.yaml"
    config.write_text(text)
    run = tmp_path / "run"
    assert vapmodel_main(["train", "--shards", str(shards), "--config", str(config), "--out", str(run)]) == 2
    err = one_line_error(capsys)
    assert all(part in err for part in expected), err
    assert "<unicode string>" not in err and not run.exists()


@pytest.mark.parametrize(
    ("arguments", "expected"),
    [
        (["--set", "face_crf=99"], "--set face_crf=99: face_crf must be in [0, 51], got 99"),
        (["--set", "chunk_s=nan"], "chunk_s must be a finite number"),
        (["--set", "crop=tight"], "crop must be one of talknet, box, head"),
        (["--set", "detector=nope"], "detector must be one of haar"),
        (["--set", "chunk_sec=8"], "unknown key(s) chunk_sec; known: chunk_s, window_s"),
        (["--window-s", "90"], "--window-s 90.0: chunk_s/window_s/stride_s"),
        # a stride past the window left gaps between chunks and crashed the build
        (["--chunk-s", "2", "--window-s", "0.4", "--stride-s", "0.8"], "stride_s=0.8 is longer than window_s=0.4"),
    ],
)
def test_build_refuses_bad_settings_before_creating_anything(
    arguments: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "shards"
    assert vapdata_main(["build", "noxi", "--root", str(tmp_path), "--out", str(out), *arguments]) == 2
    assert expected in one_line_error(capsys)
    assert not out.exists()


def test_build_shorthand_flags_check_the_settings_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:  # argparse: usage, then the flag's error
        vapdata_main(["build", "noxi", "--root", str(tmp_path), "--out", str(tmp_path / "o"), "--face-crf", "60"])
    assert stop.value.code == 2
    assert "argument --face-crf: setting face_crf must be in [0, 51], got 60" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", sorted(BUILD_FILES))
def test_build_names_the_faulty_config_file(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, expected = BUILD_FILES[name]
    config = tmp_path / f"{name}.yaml"
    config.write_text(text)
    out = tmp_path / "shards"
    assert vapdata_main(["build", "noxi", "--root", str(tmp_path), "--config", str(config), "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert all(part in err for part in expected), err
    assert not out.exists()
