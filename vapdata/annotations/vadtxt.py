"""Layout C voice-activity files: ``vad_<role>.txt``, one segment per line.

Lines are ``<name> <start_s> <end_s> [speech|silence]`` (whitespace separated); a line
without a tag counts as speech. These come from a pyannote VAD in third-party
turn-taking code and cover the whole session, silences included.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

from vapdata.annotations.validate import AnnotationFormatError, check_span
from vapdata.fsutil import atomic_write_bytes, read_text

SPEECH, SILENCE = "speech", "silence"


class VadRow(NamedTuple):
    name: str
    start: float
    end: float
    label: str


def read_vad_txt(path: str | os.PathLike) -> list[VadRow]:
    """All rows of a ``vad_*.txt`` file, in file order; a bad row raises AnnotationFormatError."""
    rows = []
    for number, line in enumerate(read_text(path).splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            name, start, end = parts[0], float(parts[1]), float(parts[2])
        except (IndexError, ValueError):
            raise AnnotationFormatError(
                f"{path}:{number}: expected '<name> <start> <end> [speech]', got {line!r}"
            ) from None
        check_span(start, end, f"{path}:{number}")
        label = parts[3].strip("[]").lower() if len(parts) > 3 else SPEECH
        rows.append(VadRow(name, start, end, label))
    return rows


def speech_segments(path: str | os.PathLike) -> list[tuple[float, float]]:
    """Sorted (start, end) of the speech rows of a ``vad_*.txt`` file."""
    return sorted((r.start, r.end) for r in read_vad_txt(path) if r.label == SPEECH)


def write_vad_txt(
    path: str | os.PathLike,
    segments: list[tuple[float, float]],
    name: str,
    duration_s: float | None = None,
) -> Path:
    """Write speech segments with the silences between them, as layout C has them."""
    lines, cursor = [], 0.0
    for start, end in sorted(segments):
        if start > cursor:
            lines.append(f"{name} {cursor:.6f} {start:.6f} [{SILENCE}]")
        lines.append(f"{name} {start:.6f} {end:.6f} [{SPEECH}]")
        cursor = max(cursor, end)
    if duration_s is not None and duration_s > cursor:
        lines.append(f"{name} {cursor:.6f} {duration_s:.6f} [{SILENCE}]")
    atomic_write_bytes(path, "".join(line + "\n" for line in lines).encode("utf-8"))
    return Path(path)
