"""Tar I/O of shard format v1: reproducible session shards, their names, reading them back.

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

from vapdata.index import ShardInfo, index_path, read_index, read_index_file
from vapdata.shards.codecs import Chunk, ShardFormatError, decode_sample

DEFAULT_SHARD_BYTES = 256 * 1024 * 1024
TAR_MTIME = 0  # fixed member mtime: same inputs -> same tar bytes
TAR_OWNER = "vapdata"
TAR_MODE = 0o444
PARTIAL_SUFFIX = ".partial"  # shards being written; never matched by "*.tar"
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
    path = index_path(shards_dir)
    if not path.is_file():
        return {}
    return {shard.name: shard for entry in read_index_file(path) for shard in entry.shards}


def iter_checked_samples(
    path: str | os.PathLike, expected: ShardInfo | None, sha256: bool = False
) -> Iterator[dict]:
    """Raw samples of one shard checked against its index record (None: unchecked).

    The size (and with ``sha256`` the checksum) is compared before anything is read and
    the sample count after the last sample, so a shard truncated or replaced since the
    build raises ShardFormatError naming it instead of giving fewer chunks.
    """
    path = Path(path)
    if expected is not None:
        _check_shard_file(path, expected, sha256)
    count = 0
    for sample in iter_shard_samples(path):
        count += 1
        yield sample
    if expected is not None and count != expected.samples:
        raise ShardFormatError(
            f"{path}: {count} samples, the index says {expected.samples}; {REBUILD_HINT}"
        )


def _check_shard_file(path: Path, expected: ShardInfo, sha256: bool) -> None:
    if not path.is_file():
        raise ShardFormatError(f"{path}: missing, the index lists it; {REBUILD_HINT}")
    size = path.stat().st_size
    if size != expected.bytes:
        raise ShardFormatError(f"{path}: {size} bytes, the index says {expected.bytes}; {REBUILD_HINT}")
    if sha256 and file_sha256(path) != expected.sha256:
        raise ShardFormatError(f"{path}: sha256 differs from the index; {REBUILD_HINT}")


def iter_indexed_samples(paths: Iterable[str | os.PathLike], sha256: bool = False) -> Iterator[dict]:
    """Raw samples of several shards, in order, each shard checked against the index of
    its directory (:func:`iter_checked_samples`; ``sha256`` also compares checksums)."""
    indexes: dict[Path, dict[str, ShardInfo]] = {}
    for path in map(Path, paths):
        if path.parent not in indexes:
            indexes[path.parent] = indexed_shards(path.parent)
        yield from iter_checked_samples(path, indexes[path.parent].get(path.name), sha256)


def iter_shard_chunks(
    paths: Iterable[str | os.PathLike], audio_dtype: str = "float32", sha256: bool = False
) -> Iterator[Chunk]:
    """Decoded chunks of several shards, in order, checked as :func:`iter_indexed_samples`."""
    for sample in iter_indexed_samples(paths, sha256):
        yield decode_sample(sample, audio_dtype)


def session_shards(shards_dir: str | os.PathLike, session_ids: Sequence[str]) -> list[str]:
    """Paths of the shards of the given sessions, per the index, in index order.

    The training loader selects a split or fold this way: ids from splits.json -> shards.
    Unknown ids raise KeyError naming them.
    """
    by_id = {entry.id: entry for entry in read_index(shards_dir)}
    unknown = [sid for sid in session_ids if sid not in by_id]
    if unknown:
        raise KeyError(f"sessions not in the index of {shards_dir}: {unknown}")
    return [
        os.fspath(Path(shards_dir) / shard.name)
        for sid in session_ids
        for shard in by_id[sid].shards
    ]


def chunk_at(shards_dir: str | os.PathLike, shards: Sequence[ShardInfo], start_s: float) -> Chunk | None:
    """The decoded chunk of a session that starts at or before ``start_s`` and covers the
    most after it (``shards``: the session's index records, in order; each shard checked
    against its record)."""
    best = None
    for shard in shards:
        for sample in iter_checked_samples(Path(shards_dir) / shard.name, shard):
            chunk = decode_sample(sample)
            if chunk.meta["start_s"] <= start_s or best is None:
                best = chunk
            else:
                return best
    return best
