"""Small helpers shared by several test modules (imported as ``from helpers import ...``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vapdata.annotations.vadtxt import SPEECH, read_vad_txt
from vapmodel.objective import segments_to_va


def fixture_va(folder: Path, frame_hz: int) -> np.ndarray:
    """VA of a fixture session from its vad_*.txt [speech] rows (duration = last end)."""
    rows = [read_vad_txt(folder / f"vad_{role}.txt") for role in ("expert", "novice")]
    duration = max(row.end for role_rows in rows for row in role_rows)
    segments = [[(r.start, r.end) for r in role_rows if r.label == SPEECH] for role_rows in rows]
    return segments_to_va(segments, duration, frame_hz)
