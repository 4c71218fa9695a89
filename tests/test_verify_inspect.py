"""`vapdata verify`, `vapdata inspect` and `vapdata index` on a small built directory."""

from __future__ import annotations

import json

import pytest
from helpers import FAST, build, make_session

from vapdata.cli import main as vapdata_main


@pytest.fixture()
def shards(tmp_path):
    sessions = [make_session(tmp_path / "corpus", n, language) for n, language in ((1, "en"), (2, "fr"))]
    out = tmp_path / "shards"
    assert build(sessions, out, config=FAST).ok
    return out


def test_verify_passes_on_a_fresh_build(shards, capsys):
    assert vapdata_main(["verify", str(shards), "--no-progress"]) == 0
    assert "2/2 sessions ok" in capsys.readouterr().out


def test_verify_fails_on_a_changed_shard(shards, capsys):
    victim = sorted(shards.glob("fake-002-*.tar"))[0]
    data = bytearray(victim.read_bytes())
    data[2000] ^= 0xFF
    victim.write_bytes(bytes(data))
    (shards / "fake-009-000000.tar.partial").write_bytes(b"x")
    assert vapdata_main(["verify", str(shards), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "FAIL fake/002" in out and "sha256" in out and "fake/001" not in out.split("FAIL")[-1]
    assert "interrupted build" in out


def test_verify_fails_when_an_index_sample_count_is_wrong(shards, capsys):
    path = shards / "index.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    records[0]["shards"][0]["samples"] += 1
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert vapdata_main(["verify", str(shards), "--no-progress"]) == 1
    assert "samples, the index says" in capsys.readouterr().out


def test_inspect_summarises_per_language_and_draws_a_contact_sheet(shards, tmp_path, capsys):
    png = tmp_path / "sheet.png"
    assert vapdata_main(["inspect", str(shards), "--png", str(png), "--seconds", "6"]) == 0
    out = capsys.readouterr().out
    assert "2 sessions" in out and "[en] 1 sessions" in out and "[fr] 1 sessions" in out
    assert "events:" in out and "coverage" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_inspect_refuses_an_unknown_session(shards, capsys):
    assert vapdata_main(["inspect", str(shards), "--session", "fake/404"]) == 2
    assert "fake/404" in capsys.readouterr().err


def test_index_without_parts_is_a_clear_error(shards, capsys):
    assert vapdata_main(["index", str(shards)]) == 2
    assert "--part" in capsys.readouterr().err


def test_inspect_png_into_a_missing_folder_is_a_one_line_error(shards, tmp_path, capsys):
    png = tmp_path / "no" / "such" / "sheet.png"
    assert vapdata_main(["inspect", str(shards), "--png", str(png)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0] and str(png.parent) in err[0]


def test_verify_lists_corpus_sessions_that_were_never_built(tmp_path, capsys):
    corpus, out = tmp_path / "corpus", tmp_path / "shards"
    assert vapdata_main(["synth", "--out", str(corpus), "--sessions", "2", "--minutes", "0.1",
                         "--complete"]) == 0  # fmt: skip
    assert vapdata_main(["build", "noxi", "--root", str(corpus), "--out", str(out), "--no-progress",
                         "--sessions", "noxi/001", "--chunk-s", "8", "--window-s", "4"]) == 0  # fmt: skip
    capsys.readouterr()
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 0  # built sessions are fine
    out_text = capsys.readouterr().out
    assert "WARN noxi/026: in the noxi corpus" in out_text and "never built" in out_text
    assert "noxi/001:" not in out_text


def test_quiet_hides_warnings_of_commands_but_not_their_results(tmp_path, capsys):
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2, 3)]
    shards = tmp_path / "shards"
    assert build(sessions, shards, config=FAST).ok
    assert vapdata_main(["splits", "--shards", str(shards), "--out", str(tmp_path / "s.json"), "-q"]) == 0
    captured = capsys.readouterr()
    assert "train" in captured.out and "WARNING" not in captured.err
    assert vapdata_main(["splits", "--shards", str(shards), "--out", str(tmp_path / "t.json")]) == 0
    assert "WARNING" in capsys.readouterr().err  # 3 sessions: splits warns about small groups
