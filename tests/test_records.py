"""vapdata.records: typed, versioned JSON records read back strictly, older versions upgraded."""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass, field
from typing import Any, ClassVar

import pytest

from vapdata.fsutil import atomic_write_bytes
from vapdata.records import Record, RecordError
from vapdata.shards import ChunkLayout


@dataclass(frozen=True)
class Part(Record):
    name: str
    size: int = 0


@dataclass(frozen=True)
class Thing(Record):
    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = 2
    READABLE: ClassVar[tuple[int, ...]] = (1, 2)
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"note"})

    title: str
    weight: float
    parts: list[Part] = field(default_factory=list)
    layout: ChunkLayout = ChunkLayout()
    tags: dict[str, str] = field(default_factory=dict)
    language: str | None = None
    note: str | None = None
    format_version: int = 2

    @classmethod
    def upgrade(cls, data: dict[str, Any], version: int, where: str) -> dict[str, Any]:
        return {"tags": {}, **data}  # format 1 had no tags


def test_a_record_round_trips_through_json_with_nested_records():
    thing = Thing("t", 2, [Part("p", 3)], ChunkLayout(8.0, 4.0, 0.5), {"k": "v"})
    data = json.loads(json.dumps(thing.to_dict()))
    assert "note" not in data  # an optional field at None is left out
    assert data["layout"] == {"chunk_s": 8.0, "window_s": 4.0, "stride_s": 0.5, "frame_hz": 25}
    assert Thing.from_dict(data, "thing.json") == thing
    assert Thing.from_dict({**data, "note": "n"}, "thing.json").note == "n"


def test_missing_unknown_and_mistyped_fields_are_errors_naming_the_file():
    data = Thing("t", 2.5, [Part("p")]).to_dict()
    cases = {
        "thing.json: missing language, weight": {k: v for k, v in data.items() if k not in ("weight", "language")},
        "thing.json: unknown fields colour": {**data, "colour": "red"},
        "thing.json: weight must be a number, got \"heavy\"": {**data, "weight": "heavy"},
        "thing.json: parts\\[0\\]: missing size": {**data, "parts": [{"name": "p"}]},
        "thing.json: parts must be a JSON list": {**data, "parts": {"name": "p"}},
        "thing.json: layout: .*not a multiple of stride_s": {**data, "layout": {**data["layout"], "stride_s": 0.7}},
        "thing.json: format_version 3; this tool reads 1, 2": {**data, "format_version": 3},
        "thing.json: missing format_version": {k: v for k, v in data.items() if k != "format_version"},
        "thing.json: title must be a string, got 5": {**data, "title": 5},
        "thing.json: parts\\[0\\]: size must be an integer, got true": {**data, "parts": [{"name": "p", "size": True}]},
    }
    for message, bad in cases.items():
        with pytest.raises(RecordError, match=message):
            Thing.from_dict(bad, "thing.json")


def test_an_older_version_goes_through_the_upgrade_hook_and_keeps_its_version():
    data = {k: v for k, v in Thing("t", 1.0).to_dict().items() if k != "tags"}
    with pytest.raises(RecordError, match="missing tags"):
        Thing.from_dict(data, "thing.json")  # the current version must have every field
    old = Thing.from_dict({**data, "format_version": 1}, "thing.json")
    assert old.tags == {} and old.format_version == 1


def test_read_names_a_missing_or_malformed_file(tmp_path):
    with pytest.raises(RecordError, match="thing.json: not found"):
        Thing.read(tmp_path / "thing.json")
    (tmp_path / "thing.json").write_text("{")
    with pytest.raises(RecordError, match="thing.json: not JSON"):
        Thing.read(tmp_path / "thing.json")
    (tmp_path / "thing.json").write_text("[]")
    with pytest.raises(RecordError, match="expected a JSON object, got list"):
        Thing.read(tmp_path / "thing.json")


def test_atomic_writes_get_the_mode_open_would_give_and_leave_the_umask_alone(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    atomic_write_bytes(tmp_path / "a.json", b"{}")
    with open(tmp_path / "b.json", "wb"):
        pass
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == stat.S_IMODE((tmp_path / "b.json").stat().st_mode)
    assert os.umask(umask) == umask  # unchanged by the write
