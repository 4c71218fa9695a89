"""The shard format: chunk layout, sample encoding/decoding, reproducible tar writing, reading.

The contract is docs/shard-format.md. :mod:`~vapdata.shards.layout` holds the chunk and
window geometry, :mod:`~vapdata.shards.codecs` the sample encoders and decoders,
:mod:`~vapdata.shards.meta` the ``meta.json`` record, :mod:`~vapdata.shards.format1` the
upgrade of format-1 records, :mod:`~vapdata.shards.tario` the tar shards. The names below
are the package's API.
"""

from __future__ import annotations

from vapdata.shards.codecs import (
    Chunk,
    FaceCodec,
    ShardFormatError,
    decode_faces,
    decode_sample,
    encode_faces,
    encode_sample,
)
from vapdata.shards.layout import ChunkLayout, ChunkSpan, LayoutError, samples_per_frame
from vapdata.shards.tario import (
    DEFAULT_SHARD_BYTES,
    PARTIAL_SUFFIX,
    SessionShardWriter,
    chunk_at,
    file_sha256,
    iter_indexed_samples,
    iter_session_frames,
    iter_shard_chunks,
    iter_shard_samples,
    sample_key,
    session_shards,
)

__all__ = [
    "DEFAULT_SHARD_BYTES",
    "PARTIAL_SUFFIX",
    "Chunk",
    "ChunkLayout",
    "ChunkSpan",
    "FaceCodec",
    "LayoutError",
    "SessionShardWriter",
    "ShardFormatError",
    "chunk_at",
    "decode_faces",
    "decode_sample",
    "encode_faces",
    "encode_sample",
    "file_sha256",
    "iter_indexed_samples",
    "iter_shard_chunks",
    "iter_session_frames",
    "iter_shard_samples",
    "sample_key",
    "samples_per_frame",
    "session_shards",
]
