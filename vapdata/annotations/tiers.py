"""Interval tiers written as an ELAN ``.eaf`` (pympi-ling) or a Praat TextGrid (praatio).

A :class:`Tier` is a named list of labelled intervals in seconds, the common ground of
ELAN tiers and Praat interval tiers. Intervals of one tier must not overlap (Praat's
rule; ELAN's top-level tiers follow it too). Both files are written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from vapdata.fsutil import atomic_output, atomic_write_bytes

EAF_AUTHOR = "mmvap"


class Interval(NamedTuple):
    """One labelled stretch of a tier, in seconds."""

    start: float
    end: float
    label: str


@dataclass
class Tier:
    """A named tier of non-overlapping intervals (kept sorted by start)."""

    name: str
    intervals: list[Interval] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.intervals = sorted(Interval(float(s), float(e), str(label)) for s, e, label in self.intervals)
        for before, after in zip(self.intervals, self.intervals[1:]):
            if after.start < before.end:
                raise ValueError(f"tier {self.name!r}: intervals {before} and {after} overlap")
        for interval in self.intervals:
            if not interval.end > interval.start >= 0:
                raise ValueError(f"tier {self.name!r}: interval {interval} is empty or before 0")


def write_eaf(path: str | os.PathLike, tiers: Sequence[Tier], media: Sequence[str | os.PathLike] = ()) -> Path:
    """An ELAN document with one top-level tier per :class:`Tier` (times in whole ms).

    ``media`` files are linked so ELAN opens them with the annotations.
    """
    from pympi import Elan

    eaf = Elan.Eaf(author=EAF_AUTHOR)
    eaf.remove_tier("default")
    folder = Path(path).resolve().parent
    for media_path in (Path(m).resolve() for m in media):
        eaf.add_linked_file(media_path.as_uri(), relpath=_relative_url(media_path, folder))
    for tier in tiers:
        eaf.add_tier(tier.name)
        for interval in tier.intervals:
            eaf.add_annotation(tier.name, _ms(interval.start), _ms(interval.end), interval.label)
    document = Elan.to_string(eaf, encoding="UTF-8")
    if not document.startswith(b"<?xml"):
        document = b'<?xml version="1.0" encoding="UTF-8"?>\n' + document
    atomic_write_bytes(path, document)
    return Path(path)


def write_textgrid(path: str | os.PathLike, tiers: Sequence[Tier], duration_s: float) -> Path:
    """A Praat TextGrid (long text format) of interval tiers over [0, ``duration_s``]."""
    from praatio import textgrid

    grid = textgrid.Textgrid(minTimestamp=0.0, maxTimestamp=float(duration_s))
    for tier in tiers:
        grid.addTier(textgrid.IntervalTier(tier.name, list(tier.intervals), 0.0, float(duration_s)))
    with atomic_output(path) as tmp:
        grid.save(str(tmp), format="long_textgrid", includeBlankSpaces=True, reportingMode="error")
    return Path(path)


def _relative_url(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder`` as ELAN writes it (``./a.wav``, ``../rec/a.wav``)."""
    relative = Path(os.path.relpath(path, folder)).as_posix()
    return relative if relative.startswith("..") else f"./{relative}"


def _ms(seconds: float) -> int:
    return int(round(seconds * 1000))
