"""A sample's ``meta.json`` as a typed, versioned record (fields: docs/shard-format.md).

Every chunk of a session shares the session fields and adds its own place on the
timeline. Format-1 samples are upgraded by :mod:`vapdata.shards.format1`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from vapdata.constants import READABLE_SHARD_FORMATS, SHARD_FORMAT_VERSION
from vapdata.records import Record
from vapdata.shards.format1 import upgrade_meta
from vapdata.shards.layout import ChunkLayout


@dataclass(frozen=True)
class SampleMeta(Record):
    """``meta.json`` of one sample: the session it belongs to, how it was built, where it lies."""

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = SHARD_FORMAT_VERSION
    READABLE: ClassVar[tuple[int, ...]] = READABLE_SHARD_FORMATS
    UPGRADE_HINT: ClassVar[str] = "rebuild the shards or upgrade vapdata"
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"av_offsets"})  # the index keeps them

    session: str
    corpus: str
    language: str | None
    roles: list[str]
    frame_hz: int
    sample_rate: int
    session_n_frames: int
    n_chunks: int
    layout: ChunkLayout
    va_source: str
    detector: dict[str, Any]
    crop: dict[str, Any]
    face_lookahead: int
    face_codec: dict[str, Any]
    av_shift_applied: list[float]
    tool_version: str
    chunk_index: int
    start_frame: int
    n_frames: int
    start_s: float
    end_s: float
    format_version: int = SHARD_FORMAT_VERSION
    av_offsets: list[dict[str, Any]] | None = None  # written by builds before offsets were per session

    @classmethod
    def upgrade(cls, data: dict[str, Any], version: int, where: str) -> dict[str, Any]:
        return upgrade_meta(data)
