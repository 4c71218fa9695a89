"""The session index (``index.jsonl``) of a shard directory; see docs/shard-format.md.

`vapdata build` writes one :class:`IndexEntry` per built session; `vapdata splits`,
`verify`, `inspect` and `vapmodel` read it. A ``--part i/n`` build writes a partial
index (:func:`partial_index_name`) that :func:`merge_indexes` combines into the final
one. Files are JSON Lines, sorted by session id, written atomically.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from vapdata.constants import FRAME_HZ, INDEX_NAME, READABLE_SHARD_FORMATS, SHARD_FORMAT_VERSION
from vapdata.errors import InputError
from vapdata.faces.crop import DEFAULT_CROP
from vapdata.fsutil import atomic_write_bytes
from vapdata.records import Record, RecordError
from vapdata.shards.format1 import upgrade_index_entry
from vapdata.shards.layout import ChunkLayout

PARTIAL_PREFIX = "index.part-"


class SessionIndexError(InputError, ValueError):
    """An index that cannot be read or merged; the message says which file and why."""


class MissingIndexError(SessionIndexError, FileNotFoundError):
    """A shard directory without ``index.jsonl`` (a FileNotFoundError too, for older callers)."""


@dataclass
class ShardInfo(Record):
    """One tar shard of a session."""

    name: str
    sha256: str
    bytes: int
    samples: int


@dataclass
class IndexEntry(Record):
    """One built session, as listed in ``index.jsonl`` (fields: docs/shard-format.md).

    ``chunk_layout`` is the layout this session was built with (a partial rebuild may
    leave sessions of several layouts in one directory); ``face_lookahead`` the frames of
    later video its face crops may use. Format-1 entries are upgraded by
    :mod:`vapdata.shards.format1`; keys written by a newer tool are kept in ``extra``.
    """

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = SHARD_FORMAT_VERSION
    READABLE: ClassVar[tuple[int, ...]] = READABLE_SHARD_FORMATS
    EXTRA: ClassVar[str] = "extra"
    UPGRADE_HINT: ClassVar[str] = "rebuild the shards or upgrade the tool"

    id: str
    corpus: str
    language: str | None
    duration_s: float
    n_frames: int
    va_source: str
    va_segments: dict[str, list[list[float]]] = field(default_factory=lambda: {"a": [], "b": []})
    shards: list[ShardInfo] = field(default_factory=list)
    n_samples: int = 0
    face_coverage: list[float] = field(default_factory=list)  # per speaker [a, b]
    input_fingerprint: str = ""
    config_fingerprint: str = ""
    tool_version: str = ""
    format_version: int = SHARD_FORMAT_VERSION
    roles: list[str] = field(default_factory=list)  # [role A, role B]
    av_offsets: list[dict[str, Any]] = field(default_factory=list)  # per speaker, as in meta.json
    av_shift_frames: list[int] = field(default_factory=lambda: [0, 0])
    chunk_layout: ChunkLayout = ChunkLayout()
    crop: str = DEFAULT_CROP  # crop preset name
    face_lookahead: int = 0  # frames of later video the face crops may use
    original_name: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # fields written by newer tools, kept as is

    def __post_init__(self) -> None:
        self.shards = [s if isinstance(s, ShardInfo) else ShardInfo(**s) for s in self.shards]
        clash = sorted(set(self.extra) & set(self.__dataclass_fields__))
        if clash:
            raise ValueError(f"extra holds the entry's own fields {clash}: pass them as fields")

    @property
    def hours(self) -> float:
        return self.duration_s / 3600.0

    @classmethod
    def upgrade(cls, data: dict[str, Any], version: int, where: str) -> dict[str, Any]:
        return upgrade_index_entry(data)


def face_lookahead_of(shards_dir: str | os.PathLike) -> int:
    """The most video frames after frame t that any session's face crops at t may use.

    0: causal crops (a causal model may train on them); format-1 sessions count with the
    look-ahead of the pipeline that built them (:mod:`vapdata.shards.format1`).
    """
    return max((e.face_lookahead for e in read_index(shards_dir)), default=0)


def index_path(shards_dir: str | os.PathLike) -> Path:
    """Where the session index of a shard directory lives."""
    return Path(shards_dir) / INDEX_NAME


def check_part(part: int, n_parts: int) -> None:
    """Raise ValueError unless ``--part part/n_parts`` is a valid (1-based) part."""
    if not 1 <= part <= n_parts:
        raise ValueError(f"part {part} is not in 1..{n_parts}")


def part_tag(part: int, n_parts: int) -> str:
    """``part-PPP-of-NNN``: how the files of a ``--part part/n_parts`` build are named."""
    return f"part-{part:03d}-of-{n_parts:03d}"


def partial_index_name(part: int, n_parts: int) -> str:
    """File name of the index a ``--part part/n_parts`` build writes (1-based part)."""
    check_part(part, n_parts)
    return f"index.{part_tag(part, n_parts)}.jsonl"


def read_index_file(path: str | os.PathLike) -> list[IndexEntry]:
    """Entries of one JSON Lines index file, in file order."""
    path = Path(path)
    entries = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise SessionIndexError(f"{path}:{number}: not JSON ({error.msg})") from None
        try:
            entries.append(IndexEntry.from_dict(record, f"{path}:{number}"))
        except RecordError as error:
            raise SessionIndexError(str(error)) from None
    return entries


def read_index(shards_dir: str | os.PathLike) -> list[IndexEntry]:
    """The session index of a shard directory (``<shards_dir>/index.jsonl``)."""
    path = index_path(shards_dir)
    if not path.is_file():
        raise MissingIndexError(
            f"no session index at {path}: run `vapdata build` (or `vapdata index` after a "
            "--part build) first"
        )
    return read_index_file(path)


def write_index_file(path: str | os.PathLike, entries: list[IndexEntry]) -> Path:
    """Write entries as JSON Lines sorted by id; atomic; one entry per id."""
    _check_unique(entries, str(path))
    lines = [
        json.dumps(e.to_dict(), sort_keys=True, ensure_ascii=False)
        for e in sorted(entries, key=lambda e: e.id)
    ]
    atomic_write_bytes(path, "".join(line + "\n" for line in lines).encode("utf-8"))
    return Path(path)


def write_index(shards_dir: str | os.PathLike, entries: list[IndexEntry]) -> Path:
    """Write ``<shards_dir>/index.jsonl``."""
    return write_index_file(index_path(shards_dir), entries)


def partial_indexes(shards_dir: str | os.PathLike) -> list[Path]:
    """The partial indexes of ``--part`` builds found in a shard directory, sorted."""
    return sorted(Path(shards_dir).glob(f"{PARTIAL_PREFIX}*.jsonl"))


def merge_indexes(
    shards_dir: str | os.PathLike,
    parts: list[str | os.PathLike] | None = None,
    remove_parts: bool = False,
) -> list[IndexEntry]:
    """Merge partial indexes (default: all ``index.part-*.jsonl`` there) into ``index.jsonl``.

    Entries already in ``index.jsonl`` are kept unless a part has the same session, in
    which case the part (the newer build) wins. The same session in two parts with
    different content is an error: two builds disagree and one must be redone.
    """
    part_paths = [Path(p) for p in parts] if parts is not None else partial_indexes(shards_dir)
    if not part_paths:
        raise SessionIndexError(f"no partial indexes ({PARTIAL_PREFIX}*.jsonl) in {shards_dir}")
    existing = index_path(shards_dir)
    merged = {e.id: e for e in read_index_file(existing)} if existing.is_file() else {}
    from_parts: dict[str, tuple[IndexEntry, Path]] = {}
    for path in part_paths:
        for entry in read_index_file(path):
            if entry.id in from_parts and from_parts[entry.id][0] != entry:
                raise SessionIndexError(
                    f"session {entry.id!r} is in both {from_parts[entry.id][1].name} and "
                    f"{path.name} with different content: rebuild it with one part"
                )
            from_parts[entry.id] = (entry, path)
    merged.update({sid: entry for sid, (entry, _) in from_parts.items()})
    entries = sorted(merged.values(), key=lambda e: e.id)
    write_index(shards_dir, entries)
    if remove_parts:
        for path in part_paths:
            path.unlink()
    return entries


def _check_unique(entries: list[IndexEntry], where: str) -> None:
    seen: set[str] = set()
    for entry in entries:
        if entry.id in seen:
            raise SessionIndexError(f"session {entry.id!r} appears twice in {where}")
        seen.add(entry.id)


def session_va(entry: IndexEntry) -> np.ndarray:
    """(n_frames, 2) VA of a session from its index segments (the objective's conversion)."""
    from vapdata.va import segments_to_va

    va = segments_to_va([entry.va_segments["a"], entry.va_segments["b"]], entry.duration_s, FRAME_HZ)
    return va[: entry.n_frames]


def language_summary(entries: list[IndexEntry]) -> dict[str, dict]:
    """Per language: sessions, hours, face coverage, VA shares and event counts."""
    from vapdata.events import session_stats

    table: dict[str, dict] = defaultdict(lambda: {"sessions": 0, "hours": 0.0, "coverage": [],
                                                  "speech": [], "overlap": 0.0, "events": {}})
    for entry in entries:
        row = table[entry.language or "unknown"]
        stats = session_stats(session_va(entry), FRAME_HZ)
        row["sessions"] += 1
        row["hours"] += entry.hours
        row["coverage"] += list(entry.face_coverage)
        row["speech"].append(np.array(stats["speaking_time_s"]) / max(stats["duration_s"], 1e-9))
        row["overlap"] += stats["state_time_s"]["both"]
        for name, count in stats["event_counts"].items():
            row["events"][name] = row["events"].get(name, 0) + count
    return dict(sorted(table.items()))
