"""Dialog states and projection bins of two-speaker voice activity (numpy only).

The building blocks shared by the VAP objective (``vapmodel.objective``, torch) and the
turn-taking events (``vapdata.events``, numpy): a dataset-only user computes event counts
without loading torch. Spec: ``docs/objective-and-events.md``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_BIN_TIMES = (0.2, 0.4, 0.6, 0.8)  # seconds of the four projection bins per speaker
# Dialog states of one frame (or of the nearest bins of a label): the reference numbering.
STATE_ONLY_A, STATE_SILENCE, STATE_BOTH, STATE_ONLY_B = 0, 1, 2, 3
N_DIALOG_STATES = 4
# a + 2b gives 0 silence, 1 A, 2 B, 3 both; this table reorders that to the reference numbering.
_STATE_OF_ACTIVITY = np.array([STATE_SILENCE, STATE_ONLY_A, STATE_ONLY_B, STATE_BOTH])


def bin_frames(bin_times: Sequence[float], frame_hz: float) -> list[int]:
    """Bin durations in frames: truncated float32 products, as the reference computes them."""
    products = np.asarray(bin_times, dtype=np.float32) * np.float32(frame_hz)
    return [int(p) for p in products]


def dialog_state(active_a: np.ndarray, active_b: np.ndarray) -> np.ndarray:
    """Dialog state 0 only A, 1 silence, 2 both, 3 only B from two 0/1 activity arrays."""
    a = np.asarray(active_a).astype(np.int64)
    b = np.asarray(active_b).astype(np.int64)
    return _STATE_OF_ACTIVITY[a + 2 * b]
