"""Fault injection on output paths: collisions and unwritable places are refused before the work.

`vapmodel predict` and `vapdata build` (and `vapmodel cache`) check every output with
:func:`vapdata.cliutil.check_outputs` first: one line naming the flag, exit 2, nothing
predicted or built (docs/reliability.md, "Output paths").
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from helpers import one_line_error, write_tiny_run

from vapdata.cli import main as vapdata_main
from vapdata.constants import SAMPLE_RATE
from vapmodel.cli import main

UNWRITABLE = Path("/proc")  # not even root can create a file here


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_run(tmp_path_factory.mktemp("run"))


@pytest.fixture(scope="module")
def wav(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("audio") / "stereo.wav"
    noise = np.random.default_rng(0).normal(0, 0.1, (SAMPLE_RATE, 2))
    sf.write(path, noise, SAMPLE_RATE, subtype="PCM_16")
    return path


def test_predict_outputs_that_collide_or_cannot_be_written_are_refused_before_predicting(
    run_dir: Path, wav: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    def predict(out: Path, *extra: str) -> int:
        return main(["predict", "--checkpoint", str(run_dir), "--audio", str(wav), "--out", str(out),
                     "--no-progress", *extra])  # fmt: skip

    table = tmp_path / "table.csv"
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    (tmp_path / "folder.csv").mkdir()
    cases = [
        ((table, "--events", str(table)), f"--events {table} is also --out"),
        ((table, "--png", str(table)), f"--png {table} is also --out"),
        ((table, "--events", str(wav)), f"--events {wav} is an input"),
        ((tmp_path / "folder.csv",), "is a folder: give the file to write"),
        ((a_file / "table.csv",), f"{a_file} is a file, so nothing can be created under it"),
        ((table, "--annotations", str(a_file)), f"--annotations {a_file} is a file, not a folder"),
        ((UNWRITABLE / "table.csv",), f"cannot write in {UNWRITABLE}"),
    ]
    with monkeypatch.context() as patch:
        patch.setattr("vapmodel.predict.predict_source", lambda *a, **k: pytest.fail("predicted before refusing"))
        for args, expected in cases:
            assert predict(*args) == 2, args
            assert expected in one_line_error(capsys), args
    assert not table.exists()
    assert predict(table, "--events", str(tmp_path / "events.json")) == 0
    assert table.is_file() and (tmp_path / "events.json").is_file()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder (see the /proc cases)")
def test_a_read_only_folder_is_refused_before_predicting(
    run_dir: Path, wav: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert main(["predict", "--checkpoint", str(run_dir), "--audio", str(wav),
                     "--out", str(folder / "t.csv"), "--no-progress"]) == 2  # fmt: skip
        assert f"cannot write in {folder}" in one_line_error(capsys)
        assert vapdata_main(["build", "noxi", "--root", str(tmp_path), "--out", str(folder / "shards")]) == 2
        assert f"cannot write in {folder}" in one_line_error(capsys)
    finally:
        folder.chmod(0o755)


def test_a_zero_length_wav_is_one_line_without_python_structures(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros((0, 2)), SAMPLE_RATE, subtype="PCM_16")
    assert main(["predict", "--checkpoint", str(run_dir), "--audio", str(empty), "--out",
                 str(tmp_path / "t.csv"), "--no-progress"]) == 2  # fmt: skip
    error = one_line_error(capsys)
    assert f"{empty}: shorter than one 40 ms frame (audio_a 0.000 s)" in error
    assert "{" not in error and not (tmp_path / "t.csv").exists()


def test_build_out_that_is_a_file_lies_under_a_file_or_cannot_be_written_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root = tmp_path / "corpus"
    root.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    for out, expected in [
        (a_file, f"--out {a_file} is a file, not a folder"),
        (a_file / "shards", f"{a_file} is a file, so nothing can be created under it"),
        (UNWRITABLE / "shards", f"cannot write in {UNWRITABLE}"),
    ]:
        assert vapdata_main(["build", "noxi", "--root", str(root), "--out", str(out), "--no-progress"]) == 2
        assert expected in one_line_error(capsys)
    assert a_file.read_text() == "not a folder"
