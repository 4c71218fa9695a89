"""Fault injection on builds and shards (issue 14): kill -9, concurrent builds, a full
disk, damaged shards, a partial rebuild with another layout.

Every fault gives the right result or a clear error naming the file; nothing is silently
lost or miscounted. Builds use FakeMedia (tests/helpers.py), so each takes about a second.
"""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import pickle
import random
import signal
import subprocess
import sys
import tarfile
import time
from dataclasses import replace
from pathlib import Path

import pytest
from helpers import FAST, build, make_session

import vapdata.shards.tario as tario
from vapdata.build.config import read_build_config
from vapdata.build.lock import BuildLock, BuildLockedError
from vapdata.cli import main as vapdata_main
from vapdata.commands.build import summary_text
from vapdata.index import ShardInfo, read_index
from vapdata.shards import ShardFormatError, file_sha256, iter_shard_chunks
from vapdata.shards.tario import iter_checked_samples
from vapdata.verify import unfinished_builds
from vapmodel.data import WindowSpec, WindowStream, count_windows

TESTS = Path(__file__).resolve().parent

BUILD_SCRIPT = """
import pickle, sys
sys.path.insert(0, {tests!r})
from helpers import build
sessions = pickle.load(open(sys.argv[1], "rb"))
outcome = build(sessions, sys.argv[2], wait="--wait" in sys.argv)
sys.exit(0 if outcome.ok else 1)
"""

HOLD_LOCK_SCRIPT = """
import sys, time
from vapdata.build.lock import BuildLock
with BuildLock(sys.argv[1], command="holder"):
    print("held", flush=True)
    time.sleep(60)
"""


@pytest.fixture()
def corpus(tmp_path):
    """Three fake sessions whose input files exist, pickled for builds in subprocesses."""
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2, 3)]
    path = tmp_path / "sessions.pkl"
    path.write_bytes(pickle.dumps(sessions))
    return sessions, path


def start_build(tmp_path: Path, sessions_file: Path, out: Path, *flags: str) -> subprocess.Popen:
    script = tmp_path / "build_script.py"
    script.write_text(BUILD_SCRIPT.format(tests=str(TESTS)))
    return subprocess.Popen([sys.executable, str(script), str(sessions_file), str(out), *flags],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def shard_digests(out: Path) -> dict[str, str]:
    return {p.name: file_sha256(p) for p in sorted(out.glob("*.tar"))}


def index_without_timing(out: Path) -> list[dict]:
    return [e.to_dict() for e in read_index(out)]


# --- kill -9 ----------------------------------------------------------------------------


def test_builds_killed_at_random_points_resume_to_identical_bytes(tmp_path, corpus):
    sessions, sessions_file = corpus
    started = time.perf_counter()
    assert start_build(tmp_path, sessions_file, tmp_path / "clean").wait(120) == 0
    duration = time.perf_counter() - started
    rng = random.Random(14)
    out = tmp_path / "killed"
    kills = 0
    for _ in range(3):
        process = start_build(tmp_path, sessions_file, out)
        time.sleep(rng.uniform(0.3, 1.0) * duration)
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
            kills += 1
        process.wait(60)
    assert kills >= 1
    if (out / "build_report.json").is_file() and not (out / "build.finished").is_file():
        assert unfinished_builds(out)  # verify tells that the build did not finish
    assert start_build(tmp_path, sessions_file, out).wait(120) == 0
    assert shard_digests(out) == shard_digests(tmp_path / "clean")
    assert index_without_timing(out) == index_without_timing(tmp_path / "clean")
    assert not list(out.glob("*.partial")) and not (out / "build.lock").exists()
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 0


# --- one build per --out -------------------------------------------------------------------


def test_a_second_build_fails_at_once_naming_the_holder(tmp_path, corpus, capsys):
    sessions, _ = corpus
    out = tmp_path / "shards"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK_SCRIPT, str(out)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"held"
        with pytest.raises(BuildLockedError, match=f"pid {holder.pid} on "):
            build(sessions, out)
        assert not list(out.glob("*.tar")) and not (out / "index.jsonl").exists()
        assert unfinished_builds(out) == []  # nothing was started, nothing to report
    finally:
        holder.kill()
        holder.wait()
    # the holder is dead now: its lock is stale and is taken over, with a note
    outcome = build(sessions, out)
    assert outcome.ok
    report = json.loads(outcome.report_path.read_text())
    assert report["finished"] and any("took over the lock" in note for note in report["notes"])


def test_the_cli_reports_a_held_lock_in_one_line(tmp_path, capsys):
    corpus = tmp_path / "corpus"
    assert vapdata_main(["synth", "--out", str(corpus), "--sessions", "1", "--minutes", "0.1"]) == 0
    out = tmp_path / "shards"
    capsys.readouterr()
    with BuildLock(out, command="test"):
        code = vapdata_main(["build", "noxi", "--root", str(corpus), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"pid {os.getpid()}" in err[0] and "--wait" in err[0] and "build.lock" in err[0]


def test_concurrent_builds_into_one_out_keep_every_index_entry(tmp_path, corpus):
    sessions, _ = corpus
    extra = [make_session(tmp_path / "corpus", n) for n in (4, 5)]
    files = []
    for name, group in (("first", sessions), ("second", extra)):
        files.append(tmp_path / f"{name}.pkl")
        files[-1].write_bytes(pickle.dumps(group))
    out = tmp_path / "shards"
    processes = [start_build(tmp_path, path, out, "--wait") for path in files]
    assert [p.wait(180) for p in processes] == [0, 0]
    assert [e.id for e in read_index(out)] == [f"fake/00{n}" for n in range(1, 6)]
    assert len(list(out.glob("*.tar"))) == sum(len(e.shards) for e in read_index(out))
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 0


# --- a full disk ---------------------------------------------------------------------------


class FillingFile(io.FileIO):
    """A shard file on a disk with ``budget["bytes"]`` left: ENOSPC once it is used up."""

    budget = {"bytes": 0}

    @classmethod
    def open_like_builtin(cls, path, mode="r"):
        """``open`` for the shard writer's module: writes go to the filling disk."""
        return cls(path, "w") if "w" in mode else builtins.open(path, mode)

    def write(self, data) -> int:
        if len(data) > self.budget["bytes"]:
            raise OSError(errno.ENOSPC, "No space left on device", self.name)
        self.budget["bytes"] -= len(data)
        return super().write(data)


def test_a_full_disk_fails_the_session_cleanly_stops_and_a_rerun_finishes(tmp_path, corpus, monkeypatch, capsys):
    sessions, _ = corpus
    clean = build(sessions, tmp_path / "clean")
    sizes = [sum(s.bytes for s in e.shards) for e in read_index(tmp_path / "clean")]
    out = tmp_path / "shards"
    FillingFile.budget["bytes"] = sizes[0] + sizes[1] // 2  # the disk fills during session 2
    monkeypatch.setattr(tario, "open", FillingFile.open_like_builtin, raising=False)
    outcome = build(sessions, out)
    status = {r["id"]: r["status"] for r in outcome.records}
    assert status == {"fake/001": "ok", "fake/002": "failed", "fake/003": "not built"}
    assert outcome.stop_reason and "disk full" in outcome.stop_reason and not outcome.ok
    assert not list(out.glob("*.partial"))  # the failed session's partial shards are gone
    assert [e.id for e in read_index(out)] == ["fake/001"]
    report = json.loads(outcome.report_path.read_text())
    assert report["finished"] is False and report["summary"]["failed"] == 1
    assert report["summary"]["not built"] == 1 and "disk full" in report["stop_reason"]
    assert "failed 1" in summary_text(outcome) and "not built 1" in summary_text(outcome)
    assert unfinished_builds(out) and "disk full" in unfinished_builds(out)[0]
    monkeypatch.undo()  # space freed
    rerun = build(sessions, out)
    assert rerun.ok and {r["id"]: r["status"] for r in rerun.records} == {
        "fake/001": "skipped", "fake/002": "ok", "fake/003": "ok"}
    assert shard_digests(out) == shard_digests(tmp_path / "clean") and clean.ok
    assert unfinished_builds(out) == []


# --- damaged shards ------------------------------------------------------------------------


@pytest.fixture()
def built(tmp_path, corpus):
    sessions, _ = corpus
    out = tmp_path / "shards"
    assert build(sessions[:1], out).ok
    entry = read_index(out)[0]
    return out, entry, out / entry.shards[0].name


def member_spans(path: Path) -> list[tuple[str, int, int]]:
    """(name, first data byte, end of padded data) of every member of a tar."""
    with tarfile.open(path) as tar:
        return [(m.name, m.offset_data, m.offset_data + -(-m.size // 512) * 512) for m in tar]


def test_a_shard_truncated_between_samples_is_refused_naming_it(built, capsys):
    out, entry, shard = built
    spans = member_spans(shard)
    first_key = spans[0][0].split(".")[0]
    cut = max(end for name, _, end in spans if name.startswith(first_key + "."))
    shard.write_bytes(shard.read_bytes()[:cut])  # a valid tar holding only the first sample
    with pytest.raises(ShardFormatError, match=shard.name):
        list(iter_shard_chunks([shard]))
    # even a reader that trusts the size counts the samples
    info = replace(entry.shards[0], bytes=cut)
    with pytest.raises(ShardFormatError, match=f"1 samples, the index says {info.samples}"):
        list(iter_checked_samples(shard, info))
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 1
    assert shard.name in capsys.readouterr().out


def test_a_flipped_byte_is_found_by_sha256_and_undecodable_bytes_name_the_member(built, capsys):
    out, entry, shard = built
    data = bytearray(shard.read_bytes())
    name, start, _ = next(s for s in member_spans(shard) if s[0].endswith("audio.flac"))
    data[start + 100] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError, match=f"{shard.name}: sha256 differs"):
        list(iter_shard_chunks([shard], sha256=True))
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 1
    assert "sha256" in capsys.readouterr().out
    data[start : start + 4] = b"\0\0\0\0"  # no FLAC signature: the decoder refuses the bytes
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError, match=rf"{shard.name}: .*{name.split('.')[0]}\.audio\.flac: cannot be decoded"):
        list(iter_shard_chunks([shard]))


def test_a_deleted_shard_is_refused_naming_it(built, capsys):
    out, _, shard = built
    shard.unlink()
    with pytest.raises(ShardFormatError, match=f"{shard.name}: missing"):
        list(iter_shard_chunks([shard]))
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 1
    assert f"{shard.name}: missing" in capsys.readouterr().out


def test_the_window_loader_refuses_a_truncated_shard(built):
    out, entry, shard = built
    shard.write_bytes(shard.read_bytes()[: entry.shards[0].bytes // 2])
    spec = WindowSpec(25, 50, 50, 0.5, read_build_config(out).config.layout)
    with pytest.raises(ShardFormatError, match=shard.name):
        list(WindowStream([str(shard)], spec, batch_size=4))


def test_checked_samples_without_an_index_record_are_read_unchecked(built):
    _, entry, shard = built
    assert len(list(iter_checked_samples(shard, None))) == entry.shards[0].samples
    assert isinstance(entry.shards[0], ShardInfo)


# --- a partial rebuild with another layout -------------------------------------------------


def test_a_partial_rebuild_with_another_layout_keeps_every_window(tmp_path, corpus):
    sessions, _ = corpus
    out = tmp_path / "shards"
    assert build(sessions[:2], out).ok
    other = replace(FAST, chunk_s=10.0)
    assert build(sessions[1:2], out, config=other, force=True).ok  # build_config.json now says 10 s
    entries = {e.id: e for e in read_index(out)}
    assert entries["fake/001"].chunk_layout.chunk_s == 8.0
    assert entries["fake/002"].chunk_layout.chunk_s == 10.0
    spec = WindowSpec(25, 50, 50, 0.5, read_build_config(out).config.layout)
    urls = [str(out / s.name) for e in entries.values() for s in e.shards]
    starts: dict[str, list[float]] = {sid: [] for sid in entries}
    for batch in WindowStream(urls, spec, batch_size=8):
        for sid, start in zip(batch["session"], batch["start_s"].tolist()):
            starts[sid].append(start)
    for sid, entry in entries.items():
        layout = entry.chunk_layout
        expected = [layout.window_start_frame(j) / 25 for j in range(layout.n_windows(entry.n_frames))]
        assert sorted(starts[sid]) == pytest.approx(expected), sid
        assert count_windows(entry.n_frames, spec, layout) == len(expected)
