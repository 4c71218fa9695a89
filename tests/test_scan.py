"""`vapdata scan` on generated trees of every layout and NoXi+J, with the real naming."""

from __future__ import annotations

import json

from trees import layout_a_session, layout_b_session, layout_c_session, write_metadata

from vapdata.cli import main
from vapdata.corpora.scan import scan


def mixed_tree(root):
    layout_a_session(root / "nova", "001_2016-03-17_Paris", 1)
    layout_a_session(root / "nova", "026_2016-04-06_Nottingham", 26, missing=("novice.video",))
    layout_a_session(root / "nova", "079_unknown-date_Augsburg", 79, missing=("novice.audio",))
    layout_a_session(root / "nova", "086_2022-05-10_Nara", 86, rate=16000)
    write_metadata(root / "nova", {1: "French", 26: "Klingon", 79: "Arabic", 86: "Japanese"})
    layout_b_session(root / "mm", "noxi", "train", 2, "French")
    layout_b_session(root / "mm", "noxi", "test-base", 30, None, with_audio=False)
    layout_b_session(root / "mm", "noxij", "test", 140, "Chinese", with_audio=False)
    layout_c_session(root / "third", "Paris_03", 3)
    layout_c_session(root / "third", "Nara_22", 22)


def test_scan_cli_all_layouts(tmp_path, capsys):
    mixed_tree(tmp_path)
    out_json = tmp_path / "scan.json"
    assert main(["scan", "noxi", "--root", str(tmp_path), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    for sid in ("noxi/001", "noxi/002", "noxi/003", "noxi/026", "noxi/030", "noxi/079"):
        assert sid in printed
    assert "UNUSABLE: no audio for expert (features only)" in printed
    assert "ok (missing novice video)" in printed
    report = json.loads(out_json.read_text())
    rows = {r["id"]: r for r in report["sessions"]}
    assert set(rows) == {"noxi/001", "noxi/002", "noxi/003", "noxi/026", "noxi/030", "noxi/079"}
    assert rows["noxi/001"]["layout"] == "A" and rows["noxi/001"]["language"] == "fr"
    assert rows["noxi/001"]["va_sources"] == ["nova", "vad"]
    assert rows["noxi/001"]["duration_s"] == 1.2 and rows["noxi/001"]["usable"]
    assert rows["noxi/002"]["layout"] == "B" and rows["noxi/002"]["release_split"] == "train"
    assert rows["noxi/003"]["layout"] == "C" and rows["noxi/003"]["language"] is None
    assert rows["noxi/026"]["language"] is None
    assert any("Klingon" in n for n in rows["noxi/026"]["notes"])
    assert rows["noxi/030"]["usable"] is False and rows["noxi/030"]["va_sources"] == ["transcript"]
    assert rows["noxi/030"]["streams"]["expert"]["features"] == 2
    assert rows["noxi/079"]["problems"] == ["no audio for novice"]
    summary = report["summary"]
    assert (summary["sessions"], summary["usable"], summary["unusable"]) == (6, 4, 2)
    assert summary["languages"] == {"ar": 1, "fr": 2, "unknown": 3}
    assert summary["not_found"] == 84 - 6 and "noxi/084" in report["not_found"]


def test_scan_noxij(tmp_path, capsys):
    mixed_tree(tmp_path)
    assert main(["scan", "noxij", "--root", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "noxij/086" in printed and "noxij/140" in printed and "noxij/Nara_22" in printed
    assert "noxi/001" not in printed
    report = scan("noxij", tmp_path).to_json()
    langs = {r["id"]: r["language"] for r in report["sessions"]}
    assert langs == {"noxij/086": "ja", "noxij/140": "zh", "noxij/Nara_22": None}


def test_scan_json_is_deterministic(tmp_path):
    mixed_tree(tmp_path)
    first = json.dumps(scan("noxi", tmp_path).to_json(), sort_keys=True)
    assert json.dumps(scan("noxi", tmp_path).to_json(), sort_keys=True) == first


def test_scan_empty_folder_and_manifest_error(tmp_path, capsys):
    assert main(["scan", "noxi", "--root", str(tmp_path)]) == 0
    assert "0 sessions found" in capsys.readouterr().out
    assert main(["scan", "edr", "--root", str(tmp_path)]) == 2
    assert "--manifest" in capsys.readouterr().err
