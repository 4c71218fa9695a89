"""Session index: JSON Lines round trip, determinism, version check, --part merge."""

from __future__ import annotations

import json

import pytest
from helpers import format1_index_record

from vapdata.constants import SHARD_FORMAT_VERSION
from vapdata.index import (
    IndexEntry,
    SessionIndexError,
    ShardInfo,
    index_path,
    merge_indexes,
    partial_index_name,
    read_index,
    write_index,
    write_index_file,
)


def entry(sid: str, duration: float = 120.0, **kw) -> IndexEntry:
    return IndexEntry(
        id=sid,
        corpus=sid.split("/")[0],
        language=kw.pop("language", "fr"),
        duration_s=duration,
        n_frames=int(duration * 25),
        va_source="nova:voiceactivity",
        va_segments={"a": [[0.5, 1.0]], "b": [[1.2, 2.0]]},
        shards=[ShardInfo(f"{sid.replace('/', '-')}-000000.tar", "ab" * 32, 1234, 3)],
        n_samples=3,
        face_coverage=[0.99, 0.98],
        **kw,
    )


def test_round_trip_sorted_and_byte_deterministic(tmp_path):
    entries = [entry("noxi/002"), entry("noxi/001", language=None)]
    write_index(tmp_path, entries)
    first = index_path(tmp_path).read_bytes()
    back = read_index(tmp_path)
    assert [e.id for e in back] == ["noxi/001", "noxi/002"]
    assert back[0] == entries[1] and back[1] == entries[0]
    assert isinstance(back[0].shards[0], ShardInfo)
    write_index(tmp_path, list(reversed(entries)))
    assert index_path(tmp_path).read_bytes() == first
    assert json.loads(first.splitlines()[0])["format_version"] == SHARD_FORMAT_VERSION


def test_unknown_fields_are_kept_and_unknown_version_refused(tmp_path):
    record = entry("noxi/001").to_dict() | {"future_field": 7}
    index_path(tmp_path).write_text(json.dumps(record) + "\n")
    (back,) = read_index(tmp_path)
    assert back.extra == {"future_field": 7}
    assert back.to_dict()["future_field"] == 7
    index_path(tmp_path).write_text(json.dumps(record | {"format_version": 99}) + "\n")
    with pytest.raises(SessionIndexError, match="format_version 99"):
        read_index(tmp_path)


def test_a_current_entry_without_a_field_is_an_error_naming_the_line(tmp_path):
    record = entry("noxi/001").to_dict()
    del record["chunk_layout"]
    index_path(tmp_path).write_text(json.dumps(entry("noxi/000").to_dict()) + "\n" + json.dumps(record) + "\n")
    with pytest.raises(SessionIndexError, match=r"index.jsonl:2: missing chunk_layout"):
        read_index(tmp_path)
    record["chunk_layout"] = {"chunk_s": 60.0, "window_s": 12.0, "stride_s": 0.7, "frame_hz": 25}
    index_path(tmp_path).write_text(json.dumps(record) + "\n")
    with pytest.raises(SessionIndexError, match=r"index.jsonl:1: chunk_layout: .*multiple of stride_s"):
        read_index(tmp_path)


def test_format_1_entries_are_upgraded_in_one_place(tmp_path):
    current = entry("noxi/001", av_offsets=[{"offset_s": 0.04, "peak": 0.5, "frames": 900, "reliable": True}] * 2)
    index_path(tmp_path).write_text(json.dumps(format1_index_record(current.to_dict())) + "\n")
    (old,) = read_index(tmp_path)
    assert old.format_version == 1 and old.crop == "head" and old.face_lookahead == 18
    assert [o["offset_s"] for o in old.av_offsets] == [0.04, 0.04] and not old.av_offsets[0]["reliable"]
    assert old.chunk_layout == current.chunk_layout and old.extra == {}


def test_missing_index_says_what_to_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="vapdata build"):
        read_index(tmp_path)


def test_duplicate_ids_refused(tmp_path):
    with pytest.raises(SessionIndexError, match="twice"):
        write_index(tmp_path, [entry("noxi/001"), entry("noxi/001")])


def test_merge_parts_into_index(tmp_path):
    write_index_file(tmp_path / partial_index_name(1, 2), [entry("noxi/001"), entry("noxi/003")])
    write_index_file(tmp_path / partial_index_name(2, 2), [entry("noxi/002")])
    write_index(tmp_path, [entry("noxi/003", duration=5.0), entry("noxi/009")])
    merged = merge_indexes(tmp_path, remove_parts=True)
    assert [e.id for e in merged] == ["noxi/001", "noxi/002", "noxi/003", "noxi/009"]
    assert merged[2].duration_s == 120.0  # the part (newer build) wins
    assert read_index(tmp_path) == merged
    assert not list(tmp_path.glob("index.part-*"))


def test_merge_conflict_between_parts(tmp_path):
    write_index_file(tmp_path / partial_index_name(1, 2), [entry("noxi/001")])
    write_index_file(tmp_path / partial_index_name(2, 2), [entry("noxi/001", duration=9.0)])
    with pytest.raises(SessionIndexError, match="different content"):
        merge_indexes(tmp_path)
    with pytest.raises(SessionIndexError, match="no partial"):
        merge_indexes(tmp_path / "nothing")


def test_partial_name_bounds():
    assert partial_index_name(3, 10) == "index.part-003-of-010.jsonl"
    with pytest.raises(ValueError):
        partial_index_name(0, 2)
