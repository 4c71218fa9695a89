"""What every annotation reader checks before a time becomes a segment.

One error class for all annotation formats (NOVA XML/ASCII/BINARY, CSV, ``vad_*.txt``)
so callers catch one thing, and one rule for times: a time is a finite number of
seconds no larger than :data:`MAX_PLAUSIBLE_TIME_S`, and a segment's end is not before
its start. A value that breaks the rule is a misread or a damaged file, never something
to clip: clipping ``inf`` to the session end makes a speaker talk for the rest of it.
"""

from __future__ import annotations

import math

from vapdata.errors import InputError

MAX_PLAUSIBLE_TIME_S = 1e7  # ~116 days: anything larger is a misread, not a time


class AnnotationFormatError(InputError, ValueError):
    """An annotation file that cannot be read; the message names the file and row or byte."""


def check_time(
    value: float, where: str, error: type[AnnotationFormatError] = AnnotationFormatError
) -> float:
    """``value`` if it is a plausible time in seconds, else ``error`` naming ``where``."""
    if not math.isfinite(value) or abs(value) > MAX_PLAUSIBLE_TIME_S:
        raise error(
            f"{where}: time {value!r} is not a finite number of seconds within "
            f"±{MAX_PLAUSIBLE_TIME_S:g}; fix or remove the row"
        )
    return value


def check_span(
    start: float,
    end: float,
    where: str,
    error: type[AnnotationFormatError] = AnnotationFormatError,
) -> tuple[float, float]:
    """(start, end) if both are plausible times and end >= start, else ``error`` at ``where``.

    ``error`` lets a format raise its own subclass (e.g. NovaFormatError).
    """
    check_time(start, where, error)
    check_time(end, where, error)
    if end < start:
        raise error(
            f"{where}: segment ends ({end!r}) before it starts ({start!r}); fix or remove the row"
        )
    return start, end
