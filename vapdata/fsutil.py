"""File helpers shared by every writer in vapdata: atomic writes and tolerant text reading.

Writes go to a temporary name in the same folder and are then renamed, so a killed
process never leaves a half-written file that looks complete. Text from Windows tools
(NOVA writes "ANSI") is read as UTF-8 first and as Windows-1252 when that fails.
"""

from __future__ import annotations

import contextlib
import functools
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

TEXT_FALLBACK_ENCODING = "cp1252"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    atomic_write_many([(path, data)])


def atomic_write_many(files: Iterable[tuple[str | os.PathLike, bytes]]) -> None:
    """Write several files so that each appears only once all of them are written.

    Every file is first written under a temporary name; the renames happen at the end,
    so an error while writing any of them leaves none of the final names touched.
    """
    staged: list[tuple[str, Path]] = []
    try:
        for path, data in files:
            target = Path(path)
            fd, tmp = _temp_file_beside(target)
            staged.append((tmp, target))
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
        for tmp, target in staged:
            os.replace(tmp, target)
    finally:
        for tmp, _ in staged:
            if os.path.exists(tmp):
                os.unlink(tmp)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` for writers that need a file name (encoders,
    ``torch.save``): renamed to ``path`` when the block succeeds, removed when it fails."""
    target = Path(path)
    fd, tmp = _temp_file_beside(target)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _temp_file_beside(target: Path) -> tuple[int, str]:
    """A new temporary file (open descriptor, path) in ``target``'s folder, created if
    needed, with the mode ``open()`` would give (mkstemp's 0600 would make outputs private)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, _default_file_mode())
    except OSError:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


@functools.cache
def _default_file_mode() -> int:
    """0666 minus the process umask: the mode ``open()`` would give a new file.

    Computed once per process. Linux reports the umask in /proc/self/status; elsewhere it
    can only be read by setting it, so it is set and restored once, on the first write,
    not on every write (setting it races with threads creating files at that moment).
    """
    try:
        status = Path("/proc/self/status").read_text()
        umask = int(next(line.split()[1] for line in status.splitlines() if line.startswith("Umask:")), 8)
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0)
        os.umask(umask)
    return 0o666 & ~umask


def decode_text(data: bytes) -> tuple[str, str]:
    """Decode bytes as UTF-8 (BOM allowed), else Windows-1252; return (text, encoding)."""
    try:
        return data.decode("utf-8-sig"), "utf-8"
    except UnicodeDecodeError:
        return data.decode(TEXT_FALLBACK_ENCODING, errors="replace"), TEXT_FALLBACK_ENCODING


def read_text(path: str | os.PathLike) -> str:
    """Read a text file written by a Windows or Unix tool (UTF-8, else cp1252)."""
    return decode_text(Path(path).read_bytes())[0]
