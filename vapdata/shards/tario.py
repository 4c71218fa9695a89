"""Tar I/O of the shard format: reproducible session shards, their names, reading them back.

Tars are byte-reproducible: members sorted, fixed mtime/owner/mode. A session's shards
are written under temporary names and renamed only once the whole session succeeded.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import tarfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from vapdata.shards.codecs import Chunk, ShardFormatError, decode_sample

DEFAULT_SHARD_BYTES = 256 * 1024 * 1024
TAR_MTIME = 0  # fixed member mtime: same inputs -> same tar bytes
TAR_OWNER = "vapdata"
TAR_MODE = 0o444
PARTIAL_SUFFIX = ".partial"  # shards being written; never matched by "*.tar"
if TYPE_CHECKING:  # vapdata.index imports the layout of this package: imported where used
    from vapdata.index import IndexEntry, ShardInfo

REBUILD_HINT = "the shard is damaged or was replaced: rebuild its session (`vapdata build --force --sessions ID`)"


def sample_key(slug: str, chunk_index: int) -> str:
    """WebDataset key of a chunk: ``<slug>__c<5 digits>``; never contains a dot."""
    if "." in slug:
        raise ValueError(f"session slug {slug!r} contains a dot; WebDataset keys must not")
    return f"{slug}__c{chunk_index:05d}"



def shard_name(slug: str, number: int) -> str:
    """File name of shard ``number`` of a session."""
    return f"{slug}-{number:06d}.tar"


def session_shard_paths(shards_dir: str | os.PathLike, slug: str) -> list[Path]:
    """Finished shard files of one session in a directory, sorted."""
    return sorted(Path(shards_dir).glob(f"{slug}-[0-9][0-9][0-9][0-9][0-9][0-9].tar"))


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class WrittenShard:
    """A shard written under its temporary name, waiting for :meth:`SessionShardWriter.commit`."""

    name: str
    partial: Path
    sha256: str
    bytes: int
    samples: int


class SessionShardWriter:
    """Writes one session's samples into ``<slug>-NNNNNN.tar`` shards of ~``max_bytes``.

    Shards are written as ``<name>.partial`` and only renamed by :meth:`commit`, after the
    whole session succeeded, so a killed build never leaves a complete-looking shard.
    A new shard starts when the next sample would push the current one past ``max_bytes``.
    """

    def __init__(self, shards_dir: str | os.PathLike, slug: str, max_bytes: int = DEFAULT_SHARD_BYTES):
        self.shards_dir = Path(shards_dir)
        self.slug = slug
        self.max_bytes = int(max_bytes)
        self.written: list[WrittenShard] = []
        self._tar: tarfile.TarFile | None = None
        self._handle = None
        self._size = 0
        self._samples = 0

    def write(self, sample: dict[str, bytes | str]) -> None:
        """Add one encoded sample (members written in sorted order, fixed metadata)."""
        members = sorted((k, v) for k, v in sample.items() if not k.startswith("__"))
        size = sum(_tar_member_bytes(len(v)) for _, v in members)
        if self._tar is not None and self._samples and self._size + size > self.max_bytes:
            self._close_current()
        if self._tar is None:
            self._open_next()
        key = str(sample["__key__"])
        for suffix, value in members:
            data = value.encode() if isinstance(value, str) else bytes(value)
            info = tarfile.TarInfo(f"{key}.{suffix}")
            info.size, info.mtime, info.mode = len(data), TAR_MTIME, TAR_MODE
            info.uname = info.gname = TAR_OWNER
            self._tar.addfile(info, io.BytesIO(data))
        self._size += size
        self._samples += 1

    def close(self) -> list[WrittenShard]:
        """Finish the last shard; returns every shard written (still under temporary names)."""
        if self._tar is not None:
            self._close_current()
        return self.written

    def commit(self) -> list[WrittenShard]:
        """Replace this session's old shards by the new ones (temporary names -> final)."""
        self.close()
        new_names = {w.name for w in self.written}
        for old in session_shard_paths(self.shards_dir, self.slug):
            if old.name not in new_names:
                old.unlink()
        for shard in self.written:
            os.replace(shard.partial, self.shards_dir / shard.name)
        return self.written

    def abort(self) -> None:
        """Remove every temporary file of this writer (after an error in the session).

        Closing the open shard may fail again (a full disk cannot take the tar's end
        blocks); the file is removed all the same.
        """
        if self._tar is not None:
            partial = Path(self._handle.name)
            for close in (self._tar.close, self._handle.close):
                with contextlib.suppress(OSError):  # the file is deleted: its last blocks do not matter
                    close()
            self._tar = None
            partial.unlink(missing_ok=True)
        for shard in self.written:
            shard.partial.unlink(missing_ok=True)

    def _open_next(self) -> None:
        name = shard_name(self.slug, len(self.written))
        self.shards_dir.mkdir(parents=True, exist_ok=True)
        # held open across write() calls; closed by _close_current() or abort()
        self._handle = open(self.shards_dir / (name + PARTIAL_SUFFIX), "wb")  # noqa: SIM115
        self._tar = tarfile.open(  # noqa: SIM115
            fileobj=self._handle, mode="w", format=tarfile.USTAR_FORMAT
        )
        self._size = 0
        self._samples = 0

    def _close_current(self) -> None:
        self._tar.close()
        self._handle.close()
        partial = Path(self._handle.name)
        name = partial.name[: -len(PARTIAL_SUFFIX)]
        self.written.append(
            WrittenShard(name, partial, file_sha256(partial), partial.stat().st_size, self._samples)
        )
        self._tar = None


def _tar_member_bytes(size: int) -> int:
    """Bytes a member takes in a tar: 512-byte header plus data padded to 512."""
    return 512 + -(-size // 512) * 512


def iter_shard_samples(path: str | os.PathLike) -> Iterator[dict]:
    """Raw samples of one tar shard in order: ``{"__key__", "__url__", suffix: bytes}``.

    Members are grouped by key, the part of the name before the first dot, as WebDataset
    does. Raises ShardFormatError on a truncated or non-tar file.
    """
    current: dict | None = None
    try:
        with tarfile.open(path, mode="r|") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                key, _, suffix = member.name.partition(".")
                if current is not None and current["__key__"] != key:
                    yield current
                    current = None
                if current is None:
                    current = {"__key__": key, "__url__": str(path)}
                current[suffix] = tar.extractfile(member).read()
    except (tarfile.TarError, OSError, EOFError) as error:
        raise ShardFormatError(f"{path}: not a readable tar shard ({error})") from None
    if current is not None:
        yield current


def indexed_shards(shards_dir: str | os.PathLike) -> dict[str, ShardInfo]:
    """Shard name -> its record in the index of ``shards_dir`` ({} without an index)."""
    from vapdata.index import index_path, read_index_file

    path = index_path(shards_dir)
    if not path.is_file():
        return {}
    return {shard.name: shard for entry in read_index_file(path) for shard in entry.shards}


@dataclass(frozen=True)
class ShardListing:
    """Shard records to check shards against, where they come from and how to mend a mismatch:
    a shard directory's index by default, or another listing (a feature cache's cache.json)."""

    records: dict[str, ShardInfo]
    source: str = "the index"
    hint: str = REBUILD_HINT


def iter_checked_samples(
    path: str | os.PathLike, expected: ShardInfo | None, sha256: bool = False, listing: ShardListing | None = None
) -> Iterator[dict]:
    """Raw samples of one shard checked against its record (None: unchecked), which the
    index lists unless ``listing`` says otherwise (its source and hint name them in errors).

    The size (and with ``sha256`` the checksum) is compared before anything is read and
    the sample count after the last sample, so a shard truncated or replaced since the
    build raises ShardFormatError naming it instead of giving fewer chunks.
    """
    path = Path(path)
    source, hint = (listing.source, listing.hint) if listing is not None else ("the index", REBUILD_HINT)
    if expected is not None:
        check_shard_file(path, expected, sha256, listing)
    count = 0
    for sample in iter_shard_samples(path):
        count += 1
        yield sample
    if expected is not None and count != expected.samples:
        raise ShardFormatError(f"{path}: {count} samples, {source} says {expected.samples}; {hint}")


def check_shard_file(path: Path, expected: ShardInfo, sha256: bool = False, listing: ShardListing | None = None) -> None:
    """ShardFormatError naming ``path`` unless it exists with the size (and sha256) of its record."""
    source, hint = (listing.source, listing.hint) if listing is not None else ("the index", REBUILD_HINT)
    if not path.is_file():
        raise ShardFormatError(f"{path}: missing, {source} lists it; {hint}")
    size = path.stat().st_size
    if size != expected.bytes:
        raise ShardFormatError(f"{path}: {size} bytes, {source} says {expected.bytes}; {hint}")
    if sha256 and file_sha256(path) != expected.sha256:
        raise ShardFormatError(f"{path}: sha256 differs from {source}; {hint}")


def iter_indexed_samples(
    paths: Iterable[str | os.PathLike], sha256: bool = False, listing: ShardListing | None = None
) -> Iterator[dict]:
    """Raw samples of several shards, in order, each shard checked against the index of
    its directory, or against ``listing`` when given (:func:`iter_checked_samples`;
    ``sha256`` also compares checksums)."""
    indexes: dict[Path, dict[str, ShardInfo]] = {}
    for path in map(Path, paths):
        if listing is None and path.parent not in indexes:
            indexes[path.parent] = indexed_shards(path.parent)
        records = listing.records if listing is not None else indexes[path.parent]
        yield from iter_checked_samples(path, records.get(path.name), sha256, listing)


def iter_shard_chunks(
    paths: Iterable[str | os.PathLike], audio_dtype: str = "float32", sha256: bool = False
) -> Iterator[Chunk]:
    """Decoded chunks of several shards, in order, checked as :func:`iter_indexed_samples`."""
    for sample in iter_indexed_samples(paths, sha256):
        yield decode_sample(sample, audio_dtype)


def iter_session_frames(
    paths: Sequence[str | os.PathLike], n_frames: int, audio_dtype: str = "float32"
) -> Iterator[tuple[Chunk, slice]]:
    """Each chunk of one session's shards with the slice of its frames that no earlier chunk
    held (consecutive chunks overlap), so that every frame comes exactly once. A gap between
    chunks, or a session that does not end at ``n_frames`` (the index's count), is a
    :class:`ShardFormatError`."""
    done = 0
    for chunk in iter_shard_chunks(paths, audio_dtype):
        if chunk.start_frame > done:
            raise ShardFormatError(f"{chunk.key}: frames {done}-{chunk.start_frame} are in no chunk; rebuild the session")
        yield chunk, slice(done - chunk.start_frame, chunk.n_frames)
        done = max(done, chunk.start_frame + chunk.n_frames)
    if done != n_frames:
        raise ShardFormatError(f"{Path(paths[0]).parent}: the shards hold {done} frames, the index says {n_frames}")


def session_shards(shards_dir: str | os.PathLike, sessions: Sequence[str | IndexEntry]) -> list[str]:
    """Paths of the shards of the given sessions, in the given order: index entries, or
    session ids looked up in the index of ``shards_dir``.

    The training loader selects a split or fold this way: ids from splits.json -> shards.
    Unknown ids raise KeyError naming them.
    """
    from vapdata.index import read_index

    ids = [s for s in sessions if isinstance(s, str)]
    by_id = {entry.id: entry for entry in read_index(shards_dir)} if ids else {}
    unknown = [sid for sid in ids if sid not in by_id]
    if unknown:
        raise KeyError(f"sessions not in the index of {shards_dir}: {unknown}")
    entries = [by_id[s] if isinstance(s, str) else s for s in sessions]
    return [os.fspath(Path(shards_dir) / shard.name) for entry in entries for shard in entry.shards]


def chunk_at(shards_dir: str | os.PathLike, shards: Sequence[ShardInfo], start_s: float) -> Chunk | None:
    """The decoded chunk of a session that starts at or before ``start_s`` and covers the
    most after it (``shards``: the session's index records, in order; each shard checked
    against its record)."""
    best = None
    for shard in shards:
        for sample in iter_checked_samples(Path(shards_dir) / shard.name, shard):
            chunk = decode_sample(sample)
            if chunk.meta.start_s <= start_s or best is None:
                best = chunk
            else:
                return best
    return best
