"""Live face crops for a stream: one camera frame in, that frame's crop, mask and box out.

:class:`LiveFaceTracker` is the build's causal tracking (:class:`FaceTracker` with no
look-ahead): what it returns for frame t depends only on frames <= t, so a model fed live
gets exactly the crops the shards hold for the same video.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from vapdata.constants import CROP_SIZE
from vapdata.faces.crop import DEFAULT_CROP
from vapdata.faces.detectors import FaceDetector
from vapdata.faces.pipeline import FaceStats, FaceTracker

if TYPE_CHECKING:  # the build imports the face pipeline
    from vapdata.build.config import BuildConfig

NO_BOX = np.full(4, np.nan, np.float32)


class LiveFaceTracker:
    """Causal face tracker for one camera, fed frame by frame.

    ``detector`` and ``preset`` as in ``vapdata build`` (``--detector``, ``--crop``);
    ``options`` are :class:`FaceTracker`'s (``detect_every``, ``max_gap``, ...), never a
    look-ahead.
    """

    def __init__(
        self,
        detector: str | FaceDetector = "haar",
        preset: str = DEFAULT_CROP,
        detector_options: dict[str, Any] | None = None,
        **options: Any,
    ) -> None:
        if options.pop("lookahead", 0):
            raise ValueError("a live tracker cannot look ahead: use lookahead=0")
        self._core = FaceTracker(
            detector, detector_options, CROP_SIZE, crop=preset, lookahead=0, **options
        )
        self.config = self._core.config

    @classmethod
    def from_build_config(cls, config: BuildConfig, **options: Any) -> LiveFaceTracker:
        """The tracker a build used: its ``detector``, ``detector_options`` and ``crop``
        (``build_config.json``'s ``config``; format-1 builds are read with the former
        ``head`` framing, see vapdata.shards.format1)."""
        return cls(config.detector, config.crop, config.detector_options or None, **options)

    def update(self, frame: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray]:
        """One BGR (H, W, 3) or gray (H, W) uint8 frame -> (crop, present, crop box).

        ``crop``: (112, 112) uint8 (mid-grey without a face); ``box``: (4,) float32 crop
        square x0, y0, x1, y1 in frame pixels, NaN without a face.
        """
        frame = np.asarray(frame)
        if frame.ndim == 3 and frame.shape[2] == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        (face,) = self._core.push(frame)
        box = NO_BOX.copy() if face.crop_box is None else np.asarray(face.crop_box, np.float32)
        return face.crop, face.present, box

    def reset(self) -> None:
        """Start over (a new stream): forget the track and the counts."""
        self._core.reset()

    @property
    def stats(self) -> FaceStats:
        """Face coverage and counts of the frames seen since the last reset."""
        return self._core.stats
