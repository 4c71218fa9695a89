"""One face track per video: association by IoU, gap interpolation and box smoothing.

Boxes are float arrays ``x0, y0, x1, y1``. The tracker follows the primary face (the
largest when a track starts, then the detection that overlaps it most), so a participant
video yields a single consistent track; :class:`vapdata.faces.pipeline.FaceTracker` holds
or (with look-ahead) interpolates short gaps and median-smooths the box centre and size.
"""

from __future__ import annotations

import numpy as np


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boxes."""
    width = min(a[2], b[2]) - max(a[0], b[0])
    height = min(a[3], b[3]) - max(a[1], b[1])
    if width <= 0 or height <= 0:
        return 0.0
    inter = width * height
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union)


def box_area(boxes: np.ndarray) -> np.ndarray:
    """Areas of ``(N, >=4)`` boxes."""
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


class PrimaryTrack:
    """Picks at most one box per detected frame so that the picks form one track.

    While the track is alive (its last hit at most ``max_gap`` missing frames ago) only a
    detection overlapping the last box by ``iou_threshold`` continues it; otherwise the
    largest detection starts a new track.
    """

    def __init__(self, iou_threshold: float = 0.3, max_gap: int = 10) -> None:
        self.iou_threshold = iou_threshold
        self.max_gap = max_gap
        self.last_index: int | None = None
        self.last_box: np.ndarray | None = None

    def alive(self, index: int) -> bool:
        """Whether a hit at ``index`` could still be joined to the last one."""
        return self.last_index is not None and index - self.last_index - 1 <= self.max_gap

    def choose(self, index: int, detections: np.ndarray) -> np.ndarray | None:
        """The box of ``detections`` (N, 5) continuing the track at ``index``, or None."""
        if len(detections) == 0:
            return None
        if self.alive(index):
            overlaps = [iou(self.last_box, d) for d in detections]
            best = int(np.argmax(overlaps))
            if overlaps[best] < self.iou_threshold:
                return None
        else:
            best = int(np.argmax(box_area(detections)))
        self.last_index, self.last_box = index, detections[best, :4].astype(np.float64)
        return self.last_box


def interpolate_boxes(start: np.ndarray, end: np.ndarray, weights: list[float]) -> np.ndarray:
    """``(len(weights), 4)`` boxes at the fractions ``weights`` of the way from start to end."""
    w = np.asarray(weights, np.float64).reshape(-1, 1)
    return start[None, :4] * (1 - w) + end[None, :4] * w


def median_box(boxes: np.ndarray) -> np.ndarray:
    """Box from the medians of the centres, widths and heights of ``(K, 4)`` boxes."""
    centre = np.median((boxes[:, :2] + boxes[:, 2:4]) / 2, axis=0)
    size = np.median(boxes[:, 2:4] - boxes[:, :2], axis=0)
    return np.concatenate([centre - size / 2, centre + size / 2])
