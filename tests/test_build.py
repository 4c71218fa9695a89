"""vapdata.build: per-session pipeline and corpus orchestration.

Fast tests inject synthetic streams (FakeMedia) whose values encode their own frame
index, so alignment, masks and VA can be checked exactly; end-to-end tests build tiny
`vapdata synth` corpora of each layout through the real media, face and VA modules.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    ABSENT,
    FAST,
    MEDIA,
    SEGMENTS,
    FakeMedia,
    build,
    fake_crop_box,
    format1_index_record,
    make_session,
)

from vapdata.build import (
    BuildConfig,
    RollingBuffer,
    build_session,
    input_fingerprint,
    select_part,
)
from vapdata.build.config import read_build_config
from vapdata.cli import COMMANDS
from vapdata.cli import main as vapdata_main
from vapdata.cliutil import build_parser
from vapdata.commands.build import config_from_args
from vapdata.constants import BUILD_CONFIG_NAME, NO_FACE_GREY
from vapdata.index import face_lookahead_of, read_index, read_index_file
from vapdata.records import RecordError
from vapdata.shards import iter_shard_chunks, session_shards
from vapdata.shards.format1 import FORMAT1_FACE_LOOKAHEAD
from vapdata.synth import synthesize_corpus
from vapdata.va import segments_to_va


@pytest.fixture()
def fake_build(tmp_path):
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2)]
    outcome = build(sessions, tmp_path / "shards")
    return sessions, tmp_path / "shards", outcome


def chunks_of(shards_dir: Path, session_id: str):
    return list(iter_shard_chunks(session_shards(shards_dir, [session_id])))


# --- per session, exact checks on injected streams ----------------------------------


def test_timeline_is_trimmed_to_the_shortest_stream(fake_build):
    _, shards, outcome = fake_build
    entry = read_index(shards)[0]
    assert outcome.ok and entry.n_frames == 300  # video 12.0 s is the shortest
    chunks = chunks_of(shards, entry.id)
    assert chunks[-1].meta.start_frame + chunks[-1].n_frames == 300
    for chunk in chunks:
        assert chunk.audio.shape == (2, 640 * chunk.n_frames)


def test_audio_and_faces_are_aligned_frame_by_frame(fake_build):
    _, shards, _ = fake_build
    for chunk in chunks_of(shards, "fake/001"):
        frames = chunk.start_frame + np.arange(chunk.n_frames)
        audio_frame = np.round(chunk.audio[0].reshape(chunk.n_frames, 640) * 1000).astype(int)
        assert (audio_frame == (frames % 100)[:, None]).all()
        face_value = np.median(chunk.faces[0], axis=(1, 2))
        assert np.abs(face_value - (20 + frames % 200)).max() <= 2  # lossy H.264, small error


def test_mask_marks_frames_without_a_face(fake_build):
    _, shards, _ = fake_build
    for chunk in chunks_of(shards, "fake/001"):
        frames = chunk.start_frame + np.arange(chunk.n_frames)
        expected = ~np.isin(frames, list(ABSENT))
        assert (chunk.mask[:, 1] == expected).all() and chunk.mask[:, 0].all()
        if (~expected).any():
            assert np.abs(chunk.faces[1][~expected].astype(int) - NO_FACE_GREY).max() <= 2


def test_crop_boxes_preset_and_look_ahead_are_recorded(fake_build, tmp_path):
    sessions, shards, _ = fake_build
    for chunk in chunks_of(shards, "fake/001"):
        frames = chunk.start_frame + np.arange(chunk.n_frames)
        expected = np.array([fake_crop_box(f) for f in frames], np.float32)
        np.testing.assert_array_equal(chunk.boxes[:, 0], expected)
        absent = np.isin(frames, list(ABSENT))
        assert np.isnan(chunk.boxes[absent, 1]).all()
        np.testing.assert_array_equal(chunk.boxes[~absent, 1], expected[~absent])
        assert chunk.meta.format_version == 2 and chunk.meta.face_lookahead == 0
        assert chunk.meta.crop["preset"] == "talknet"
    entry = read_index(shards)[0]
    assert entry.crop == "talknet" and face_lookahead_of(shards) == 0
    config = BuildConfig(**{**FAST.__dict__, "crop": "box", "face_lookahead": 18})
    build(sessions[:1], tmp_path / "ahead", config=config)
    assert face_lookahead_of(tmp_path / "ahead") == 18
    assert chunks_of(tmp_path / "ahead", "fake/001")[0].meta.crop["preset"] == "box"
    with pytest.raises(ValueError, match="talknet, box, head"):
        BuildConfig(crop="tight")


def test_crop_and_look_ahead_flags_reach_the_build_config(tmp_path, capsys):
    parser = build_parser("vapdata", "", COMMANDS, ["build"])
    argv = ["build", "noxi", "--root", str(tmp_path), "--crop", "box", "--face-lookahead", "5"]
    config = config_from_args(parser.parse_args(argv))
    assert config.crop == "box" and config.face_lookahead == 5
    assert config_from_args(parser.parse_args(argv[:4])).crop == "talknet"
    for bad in (["--crop", "tight"], ["--face-lookahead", "-1"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv[:4] + bad)
    assert "--crop" in capsys.readouterr().err


def test_format_1_index_counts_as_the_former_look_ahead(fake_build):
    _, shards, _ = fake_build
    path = shards / "index.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    records = [format1_index_record(r) for r in records]  # what a format-1 build wrote
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert face_lookahead_of(shards) == FORMAT1_FACE_LOOKAHEAD == 18


def test_build_config_json_reads_back_as_the_config_that_built_the_shards(fake_build):
    _, shards, _ = fake_build
    path = shards / BUILD_CONFIG_NAME
    record = read_build_config(shards)
    assert record.config == FAST and record.format_version == 2
    assert record.config.fingerprint() == read_index(shards)[0].config_fingerprint
    data = json.loads(path.read_text())
    old = {**data, "config": {k: v for k, v in data["config"].items() if k not in ("crop", "face_lookahead")}}
    old["config"]["format_version"] = 1  # what a format-1 build wrote
    path.write_text(json.dumps(old))
    assert (read_build_config(shards).config.crop, read_build_config(shards).config.face_lookahead) == ("head", 18)
    old["config"]["format_version"] = 2  # the same file claiming the current format: fields missing
    path.write_text(json.dumps(old))
    with pytest.raises(RecordError, match=f"{path}: config: missing crop, face_lookahead"):
        read_build_config(shards)


def test_va_frames_and_segments_match_the_source(fake_build):
    _, shards, _ = fake_build
    reference = segments_to_va(SEGMENTS, 12.0, 25)
    for chunk in chunks_of(shards, "fake/001"):
        s = chunk.start_frame
        assert (chunk.va == reference[s : s + chunk.n_frames]).all()
        start, end = chunk.meta.start_s, chunk.meta.end_s
        for key, track in zip("ab", SEGMENTS):
            overlapping = [list(seg) for seg in track if seg[1] > start and seg[0] < end]
            assert chunk.va_segments[key] == overlapping


def test_every_window_is_recoverable_from_exactly_one_chunk(fake_build):
    _, shards, _ = fake_build
    chunks = chunks_of(shards, "fake/001")
    layout = chunks[0].meta.layout
    reference = segments_to_va(SEGMENTS, 12.0, 25)
    n_frames = chunks[0].meta.session_n_frames
    seen = []
    for chunk in chunks:
        span = layout.chunks(n_frames)[chunk.meta.chunk_index]
        for offset in layout.windows_in_chunk(span):
            cut = chunk.va[offset : offset + layout.window_frames]
            start = span.start_frame + offset
            assert (cut == reference[start : start + layout.window_frames]).all()
            seen.append(start)
    assert seen == [layout.window_start_frame(j) for j in range(layout.n_windows(n_frames))]


def test_av_shift_is_applied_to_the_video_only_when_asked(tmp_path):
    session = make_session(tmp_path, 5)
    media = FakeMedia()
    result = build_session(session, tmp_path / "plain", FAST, media, progress=False)
    assert result.report["av_shift_frames"] == [0, 0]
    shifted_config = BuildConfig(**{**FAST.__dict__, "av_shift": True})
    # fake faces carry no mouth signal, so the estimate is unreliable and nothing shifts
    result = build_session(session, tmp_path / "shifted", shifted_config, media, progress=False)
    assert not any(o["reliable"] for o in result.report["av_offsets"])
    assert result.report["av_shift_frames"] == [0, 0]


def test_rolling_buffer_returns_the_requested_items_from_one_fixed_array():
    blocks = (np.arange(i, i + 7) for i in range(0, 70, 7))
    storage = np.empty(10, np.int64)
    buffer = RollingBuffer(blocks, storage)
    assert buffer.take(0, 10).tolist() == list(range(10))
    assert buffer.take(5, 12).tolist() == list(range(5, 12))  # overlapping request
    assert buffer.take(8, 18).tolist() == list(range(8, 18))
    assert np.shares_memory(buffer.take(9, 19), storage)  # never reallocated
    assert buffer.take(40, 43).tolist() == [40, 41, 42]  # a jump skips items unseen
    assert buffer.take(65, 75).tolist() == [65, 66, 67, 68, 69, 0, 0, 0, 0, 0]
    with pytest.raises(ValueError):
        buffer.take(0, 3)
    with pytest.raises(ValueError):
        buffer.take(70, 81)  # more than the capacity


def test_rolling_buffer_splits_blocks_larger_than_its_capacity():
    buffer = RollingBuffer([np.arange(25.0)], np.empty(4))
    assert [buffer.take(s, s + 4).tolist() for s in (0, 3, 10)] == [
        [0, 1, 2, 3], [3, 4, 5, 6], [10, 11, 12, 13]]


# --- orchestration ------------------------------------------------------------------


def test_rerun_skips_unchanged_rebuilds_changed_and_force(fake_build):
    sessions, shards, _ = fake_build
    again = build(sessions, shards)
    assert [r["status"] for r in again.records] == ["skipped", "skipped"]
    (sessions[1].speakers[0].audio).write_bytes(b"changed input")
    changed = build(sessions, shards)
    assert [r["status"] for r in changed.records] == ["skipped", "ok"]
    forced = build(sessions, shards, force=True)
    assert [r["status"] for r in forced.records] == ["ok", "ok"]
    new_config = build(sessions, shards, config=BuildConfig(**{**FAST.__dict__, "face_crf": 30}))
    assert [r["status"] for r in new_config.records] == ["ok", "ok"]


def test_input_fingerprint_does_not_depend_on_how_the_root_is_spelled(tmp_path, monkeypatch):
    absolute = make_session(tmp_path / "corpus", 1)
    monkeypatch.chdir(tmp_path)
    relative = make_session(Path("corpus"), 1)
    assert not relative.speakers[0].audio.is_absolute()
    assert input_fingerprint(relative) == input_fingerprint(absolute)


def test_killed_build_leaves_no_complete_looking_shard_and_resumes(tmp_path):
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2)]
    shards = tmp_path / "shards"
    MEDIA["fake/002"] = FakeMedia(fail_at_s=9.0)  # dies after its first chunk was written
    try:
        first = build(sessions, shards)
    finally:
        MEDIA.pop("fake/002")
    assert [r["status"] for r in first.records] == ["ok", "failed"]
    assert "simulated read error" in first.failed[0]["reason"]
    assert not list(shards.glob("fake-002-*"))  # temporary shard removed, none renamed
    assert [e.id for e in read_index(shards)] == ["fake/001"]
    # a hard kill leaves a temporary file behind: the next run removes it and builds
    (shards / "fake-002-000000.tar.partial").write_bytes(b"half a shard")
    second = build(sessions, shards)
    assert [r["status"] for r in second.records] == ["skipped", "ok"]
    assert not list(shards.glob("*.partial"))
    report = json.loads((shards / "build_report.json").read_text())
    assert report["summary"]["ok"] == 1 and report["summary"]["skipped"] == 1


def test_corrupt_session_is_reported_while_the_rest_builds(tmp_path, capsys):
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2, 3)]
    MEDIA["fake/002"] = FakeMedia(duration_a=0.0)  # no common span: cannot be built
    try:
        outcome = build(sessions, tmp_path / "shards")
    finally:
        MEDIA.pop("fake/002")
    status = {r["id"]: r["status"] for r in outcome.records}
    assert status == {"fake/001": "ok", "fake/002": "failed", "fake/003": "ok"}
    assert not outcome.ok
    report = json.loads(outcome.report_path.read_text())
    failed = [r for r in report["sessions"] if r["status"] == "failed"]
    assert failed[0]["id"] == "fake/002" and "no common span" in failed[0]["reason"]


def test_parts_split_the_work_and_merge_into_one_index(tmp_path):
    sessions = [make_session(tmp_path / "corpus", n) for n in (1, 2, 3)]
    ids = [[s.id for s in select_part(sessions, p, 2)] for p in (1, 2)]
    assert ids == [["fake/001", "fake/003"], ["fake/002"]]
    shards = tmp_path / "shards"
    for part in (1, 2):
        build(sessions, shards, part=(part, 2))
    assert len(read_index_file(shards / "index.part-001-of-002.jsonl")) == 2
    assert vapdata_main(["index", str(shards)]) == 0
    assert [e.id for e in read_index(shards)] == ["fake/001", "fake/002", "fake/003"]


def test_parallel_jobs_build_the_same_bytes(tmp_path, fake_build):
    sessions, serial, _ = fake_build
    build(sessions, tmp_path / "parallel", jobs=2)
    a = {e.id: [s.sha256 for s in e.shards] for e in read_index(serial)}
    b = {e.id: [s.sha256 for s in e.shards] for e in read_index(tmp_path / "parallel")}
    assert a == b


# --- end to end on synthetic corpora ---------------------------------------------------


def synth_corpus(root: Path, layout: str, sessions: int, minutes: float) -> Path:
    synthesize_corpus(root, sessions=sessions, minutes=minutes, layout=layout, seed=3,
                      drop_file=False, progress=False)
    return root


E2E = ["--chunk-s", "16", "--window-s", "12", "--face-preset", "veryfast", "--no-progress"]


@pytest.mark.slow
def test_end_to_end_layout_a_builds_verifies_and_reproduces(tmp_path):
    root = synth_corpus(tmp_path / "noxi", "A", sessions=2, minutes=0.4)
    out = tmp_path / "shards"
    assert vapdata_main(["build", "noxi", "--root", str(root), "--out", str(out), *E2E]) == 0
    entries = read_index(out)
    assert len(entries) == 2 and all(e.va_source.startswith("nova") for e in entries)
    assert all(min(e.face_coverage) >= 0.95 for e in entries)
    chunks = list(iter_shard_chunks(session_shards(out, [entries[0].id])))
    assert sum(c.mask.mean() for c in chunks) / len(chunks) >= 0.95
    assert vapdata_main(["verify", str(out), "--no-progress"]) == 0
    again = tmp_path / "again"
    assert vapdata_main(["build", "noxi", "--root", str(root), "--out", str(again), *E2E]) == 0
    for a, b in zip(entries, read_index(again)):
        assert [s.sha256 for s in a.shards] == [s.sha256 for s in b.shards]


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["B", "C"])
def test_end_to_end_layouts_b_and_c(tmp_path, layout):
    root = synth_corpus(tmp_path / "noxi", layout, sessions=1, minutes=0.25)
    out = tmp_path / "shards"
    assert vapdata_main(["build", "noxi", "--root", str(root), "--out", str(out), *E2E]) == 0
    (entry,) = read_index(out)
    chunks = list(iter_shard_chunks(session_shards(out, [entry.id])))
    assert chunks[-1].start_frame + chunks[-1].n_frames == entry.n_frames
    if layout == "C":  # audio only: faces are marked absent, never silently zero
        assert not any(c.mask.any() for c in chunks)
        assert all((c.faces == NO_FACE_GREY).mean() > 0.99 for c in chunks)
    assert sum(c.va.sum() for c in chunks) > 0
