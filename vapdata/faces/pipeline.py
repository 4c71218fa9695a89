"""Streaming face crops: detect (every k-th frame), track, interpolate, smooth, crop.

Frames flow through a bounded look-ahead buffer: a frame is emitted once its box can no
longer change, i.e. once no later detection could interpolate into it and the smoothing
window after it is settled. That is at most ``max_gap + smooth_window // 2 + 2`` frames,
independent of the video length.

A frame has a face (``present``) when the detector found the tracked face on it or it
lies in a gap of at most ``max_gap`` frames between two such detections. Detection runs
on every ``detect_every``-th frame while a face is tracked; after a miss it runs on the
skipped frames before it and on every frame until the next hit, so both edges of a gap
are exact. The last frame is always detected.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from fractions import Fraction
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from vapdata.faces.crop import blank_crop, crop_square, square_crop_box
from vapdata.faces.detectors import FaceDetector, make_detector
from vapdata.faces.track import PrimaryTrack, interpolate_boxes, median_box
from vapdata.media.video import TimelineStream, iter_timeline_frames

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class FaceFrame:
    """One timeline frame's face: crop (uint8, crop_size^2) and where it came from."""

    index: int
    crop: np.ndarray
    present: bool  # False: no face; the crop is the constant mid-grey one
    box: Box | None  # smoothed face box in frame pixels (x0, y0, x1, y1)
    crop_box: Box | None = None  # the square actually cut out (may extend past the frame)
    detected: bool = False  # the detector found the face on this very frame


@dataclass(frozen=True)
class FaceStats:
    """Per-video face statistics; coverage = fraction of frames with a face."""

    n_frames: int
    coverage: float
    longest_gap_frames: int
    detected_frames: int
    interpolated_frames: int

    def warning(self, threshold: float = 0.9) -> str | None:
        """A message when face coverage is below ``threshold`` (or there are no frames)."""
        if self.n_frames == 0:
            return "no video frames, so no face crops"
        if self.coverage >= threshold:
            return None
        return (
            f"face found in only {self.coverage:.1%} of {self.n_frames} frames "
            f"(threshold {threshold:.0%}; longest gap {self.longest_gap_frames} frames)"
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for reports and metadata."""
        return asdict(self)


@dataclass
class _Entry:
    """A buffered frame waiting until its box is final."""

    index: int
    frame: np.ndarray
    box: np.ndarray | None = None
    detected: bool = False
    attempted: bool = False


class FaceCropStream:
    """Iterable of :class:`FaceFrame`, one per input frame; ``stats`` after exhaustion."""

    def __init__(
        self,
        frames: Iterable[np.ndarray],
        detector: str | FaceDetector = "haar",
        detector_options: dict[str, Any] | None = None,
        crop_size: int = 112,
        margin: float = 0.25,
        offset_y: float = 0.0,
        detect_every: int = 3,
        max_gap: int = 10,
        smooth_window: int = 13,
        iou_threshold: float = 0.3,
    ) -> None:
        if detect_every < 1 or max_gap < detect_every - 1:
            raise ValueError(
                f"need detect_every >= 1 and max_gap >= detect_every - 1, "
                f"got detect_every={detect_every}, max_gap={max_gap}"
            )
        if smooth_window < 1 or smooth_window % 2 == 0:
            raise ValueError(f"smooth_window must be odd and >= 1, got {smooth_window}")
        self.detector = make_detector(detector, detector_options)
        self.frames = frames
        self.crop_size = crop_size
        self.margin = margin
        self.offset_y = offset_y
        self.detect_every = detect_every
        self.max_gap = max_gap
        self.half_window = smooth_window // 2
        self.tracker = PrimaryTrack(iou_threshold=iou_threshold, max_gap=max_gap)
        self.timeline: TimelineStream | None = None  # set by crop_video_faces
        self.config = {
            "detector": self.detector.describe(),
            "crop_size": crop_size,
            "margin": margin,
            "offset_y": offset_y,
            "detect_every": detect_every,
            "max_gap": max_gap,
            "smooth_window": smooth_window,
            "iou_threshold": iou_threshold,
        }
        self._counts = {"n": 0, "present": 0, "detected": 0, "gap": 0, "longest_gap": 0}
        self._started = False

    @property
    def stats(self) -> FaceStats:
        """Counts so far (final once the stream is exhausted)."""
        c = self._counts
        return FaceStats(
            n_frames=c["n"],
            coverage=c["present"] / c["n"] if c["n"] else 0.0,
            longest_gap_frames=c["longest_gap"],
            detected_frames=c["detected"],
            interpolated_frames=c["present"] - c["detected"],
        )

    def __iter__(self) -> Iterator[FaceFrame]:
        if self._started:
            raise RuntimeError("a FaceCropStream can be iterated only once; create a new one")
        self._started = True
        return self._generate()

    def _generate(self) -> Iterator[FaceFrame]:
        buffer: deque[_Entry] = deque()
        history: deque[np.ndarray | None] = deque(maxlen=self.half_window)
        final_upto = -1  # boxes of frames up to here can no longer change
        next_attempt = 0
        for index, frame in enumerate(self.frames):
            if not isinstance(frame, np.ndarray) or frame.ndim != 2:
                got = f"{type(frame).__name__} {getattr(frame, 'shape', '')}"
                raise TypeError(
                    f"iter_face_crops takes gray (H, W) uint8 frames, got {got}; "
                    "from a TimelineStream pass (frame for _, frame in timeline)"
                )
            entry = _Entry(index, frame)
            buffer.append(entry)
            found = False
            if index >= next_attempt:
                found = self._detect(entry, buffer)
                next_attempt = index + (self.detect_every if found else 1)
            if found or not self.tracker.alive(index + 1):
                final_upto = index
            while buffer and buffer[0].index + self.half_window <= final_upto:
                yield self._emit(buffer, history)
        if buffer and not buffer[-1].attempted:
            self._detect(buffer[-1], buffer)
        while buffer:
            yield self._emit(buffer, history)

    def _detect(self, entry: _Entry, buffer: deque[_Entry]) -> bool:
        """Detect on ``entry``; on a hit, interpolate the gap since the previous hit."""
        entry.attempted = True
        joins = self.tracker.alive(entry.index)
        previous, previous_box = self.tracker.last_index, self.tracker.last_box
        box = self.tracker.choose(entry.index, self._find(entry))
        if box is None:
            if joins:
                self._backfill(buffer, previous, entry.index)
            return False
        entry.box, entry.detected = box, True
        if joins and entry.index - previous > 1:
            between = [e for e in buffer if previous < e.index < entry.index]
            for gap_entry, gap_box in zip(
                between, interpolate_boxes(previous_box, box, len(between)), strict=True
            ):
                gap_entry.box = gap_box
        return True

    def _find(self, entry: _Entry) -> np.ndarray:
        """Detections on a frame, searched near the tracked face first while it is alive."""
        near = self.tracker.last_box if self.tracker.alive(entry.index) else None
        return self.detector.detect(entry.frame, near=near)

    def _backfill(self, buffer: deque[_Entry], hit: int, miss: int) -> None:
        """After a miss, detect on the skipped frames since the last hit up to the first miss.

        So the face's last frame before a gap is found exactly, not only to within
        ``detect_every`` frames.
        """
        for entry in buffer:
            if hit < entry.index < miss and not entry.attempted:
                entry.attempted = True
                box = self.tracker.choose(entry.index, self._find(entry))
                if box is None:
                    return
                entry.box, entry.detected = box, True

    def _emit(self, buffer: deque[_Entry], history: deque[np.ndarray | None]) -> FaceFrame:
        """Smooth, crop and count the oldest buffered frame, then forget its pixels."""
        entry = buffer.popleft()
        self._count(entry)
        if entry.box is None:
            history.append(None)
            return FaceFrame(entry.index, blank_crop(self.crop_size), False, None)
        before = _run_boxes(reversed(history))
        after = _run_boxes(later.box for later in islice(buffer, self.half_window))
        reach = min(len(before), len(after))  # symmetric: no drift at the ends of a run
        history.append(entry.box)
        smoothed = median_box(np.stack([entry.box, *before[:reach], *after[:reach]]))
        crop_box = square_crop_box(smoothed, self.margin, self.offset_y)
        return FaceFrame(
            entry.index,
            crop_square(entry.frame, crop_box, self.crop_size),
            True,
            tuple(float(v) for v in smoothed),
            crop_box,
            entry.detected,
        )

    def _count(self, entry: _Entry) -> None:
        """Update coverage, detection and gap counters with one emitted frame."""
        c = self._counts
        c["n"] += 1
        c["detected"] += entry.detected
        if entry.box is None:
            c["gap"] += 1
            c["longest_gap"] = max(c["longest_gap"], c["gap"])
        else:
            c["present"] += 1
            c["gap"] = 0


def _run_boxes(boxes: Iterable[np.ndarray | None]) -> list[np.ndarray]:
    """The boxes up to the first missing one (the neighbours within one face run)."""
    run = []
    for box in boxes:
        if box is None:
            break
        run.append(box)
    return run


def iter_face_crops(
    frames: Iterable[np.ndarray],
    detector: str | FaceDetector = "haar",
    detector_options: dict[str, Any] | None = None,
    crop_size: int = 112,
    **options: Any,
) -> FaceCropStream:
    """Stream one :class:`FaceFrame` per gray frame; see :class:`FaceCropStream` options."""
    return FaceCropStream(frames, detector, detector_options, crop_size, **options)


def crop_video_faces(
    path: str | Path,
    fps: float | Fraction = 25.0,
    n_frames: int | None = None,
    detector: str | FaceDetector = "haar",
    detector_options: dict[str, Any] | None = None,
    crop_size: int = 112,
    **options: Any,
) -> FaceCropStream:
    """Face crops of a video on its ``fps`` timeline; ``.timeline.stats`` has decode counts."""
    timeline = iter_timeline_frames(path, fps=fps, n_frames=n_frames, gray=True)
    stream = iter_face_crops(
        (frame for _, frame in timeline), detector, detector_options, crop_size, **options
    )
    stream.timeline = timeline
    return stream
