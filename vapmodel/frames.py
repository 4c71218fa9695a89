"""One 40 ms frame of input for the streaming path, and the one way to step a predictor with it.

`vapmodel predict` (recordings and shards) and `vapmodel serve` (network clients) both
turn their inputs into :class:`FrameInput` and call :func:`step_frame`, so a stream
and an offline prediction of the same inputs run exactly the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class FrameInput:
    """Audio of both speakers plus, optionally, their face crops or their raw camera frames.

    ``faces`` (2, 112, 112) uint8 crops with ``mask`` (2,) bool face present, as shards
    store them; ``frames`` two camera pictures, gray (H, W) or BGR (H, W, 3) uint8 (None
    where a speaker has no camera), tracked live by the predictor; neither for audio only.
    Recordings and the server give gray pictures: the tracker works on gray.
    """

    audio: np.ndarray  # (2, 640) float32 in [-1, 1]
    faces: np.ndarray | None = None
    mask: np.ndarray | None = None
    frames: tuple[np.ndarray | None, np.ndarray | None] | None = None


def step_frame(predictor: Any, frame: FrameInput) -> tuple[Any, np.ndarray]:
    """Step a :class:`~vapmodel.stream.StreamingPredictor` by one frame.

    Returns the step's output and the face-present flags (2,) it used (``out.mask``, e.g.
    from live tracking).
    """
    if frame.frames is not None:
        out = predictor.step_frames(frame.audio, frame.frames)
    else:
        out = predictor.step(frame.audio, frame.faces, frame.mask)
    return out, np.asarray(out.mask, bool).reshape(2)
