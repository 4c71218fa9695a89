"""`vapdata verify`, `vapdata inspect` and `vapdata index` on a small built directory."""

from __future__ import annotations

import json

import pytest
from test_build import FAST, build, make_session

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
