"""`vapdata demo`: synth -> scan -> build -> splits on a tiny corpus, from one command."""

from __future__ import annotations

import json

import pytest

from vapdata.cli import main
from vapdata.index import read_index
from vapdata.splits import load_splits


@pytest.mark.slow
def test_demo_runs_every_stage(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(
        ["demo", "--out", str(out), "--sessions", "3", "--minutes", "0.25", "--no-progress"]
    )
    printed = capsys.readouterr().out
    assert code == 0, printed
    for step in (
        "[1/4] vapdata synth",
        "[2/4] vapdata scan",
        "[3/4] vapdata build",
        "[4/4] vapdata splits",
    ):
        assert step in printed
    scan = json.loads((out / "scan.json").read_text())
    assert [s["id"] for s in scan["sessions"]] == ["noxi/001", "noxi/026", "noxi/066"]
    assert all(s["usable"] for s in scan["sessions"])
    entries = {e.id: e for e in read_index(out / "shards")}
    assert sorted(entries) == ["noxi/001", "noxi/026", "noxi/066"]
    assert all(e.va_source == "nova:voiceactivity:synth" for e in entries.values())
    assert min(entries["noxi/001"].face_coverage) >= 0.98
    assert entries["noxi/066"].face_coverage[1] == 0.0  # its novice video is missing
    splits = load_splits(out / "shards")
    fold = splits["folds"][0]
    assert sorted(fold["train"] + fold["val"] + fold["test"]) == sorted(entries)
    assert "no video" in printed  # the missing file is reported, not fatal


def test_demo_refuses_a_folder_in_use(tmp_path, capsys):
    (tmp_path / "something.txt").write_text("mine")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err
