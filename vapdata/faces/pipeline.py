"""Face crops of a video, causal by default: detect (every k-th frame), track, hold, smooth, crop.

:class:`FaceTracker` is the one tracking core, fed one gray frame at a time. With
``lookahead=0`` (the default) the crop, box and mask of frame t use only frames <= t:

- detection runs on every ``detect_every``-th frame while a face is tracked and on every
  frame after a miss; the tracked face is the largest detection when a track starts, then
  the detection that overlaps it most (:class:`PrimaryTrack`);
- a frame without a detection of the tracked face *holds* the last detected box while the
  last detection is at most ``max_gap`` frames old, and is blank (no face, grey crop)
  after that; a hold is never corrected from a later detection;
- the box is the median (centre and size) of the trailing ``smooth_window // 2 + 1`` boxes
  of the current face run, then cut by the crop preset (:mod:`vapdata.faces.crop`).

``lookahead=N`` emits frame t once frame t + N is seen and lets those N frames in: a gap
whose closing detection is within them is linearly interpolated instead of held, a gap
already known to be longer than ``max_gap`` is blank from its start, skipped frames before
a miss are detected so the gap's first frame is exact, and the median also takes up to
``min(N, smooth_window // 2)`` following boxes. ``N = max_gap + smooth_window // 2 + 2``
(18) is the former offline pipeline (TalkNet's demo: IoU tracking, gaps <= 10 frames
interpolated, median kernel 13). Memory is N + 1 frames whatever the video length.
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

from vapdata.constants import CROP_SIZE
from vapdata.faces.crop import DEFAULT_CROP, blank_crop, crop_preset, crop_square, preset_crop_box
from vapdata.faces.detectors import FaceDetector, make_detector
from vapdata.faces.track import PrimaryTrack, interpolate_boxes, median_box
from vapdata.media.video import TimelineStream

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
    interpolated_frames: int  # present without a detection on the frame: held or interpolated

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
    """A frame waiting until ``lookahead`` later frames were seen."""

    index: int
    frame: np.ndarray
    box: np.ndarray | None = None
    detected: bool = False
    attempted: bool = False


class FaceTracker:
    """The tracking core: ``push`` one gray frame, get the frames now final (in order).

    With ``lookahead=0`` every ``push`` returns exactly that frame's :class:`FaceFrame`;
    with ``lookahead=N`` it returns the frame N earlier (none for the first N pushes), and
    ``flush`` returns the rest at the end of the video.
    """

    def __init__(
        self,
        detector: str | FaceDetector = "haar",
        detector_options: dict[str, Any] | None = None,
        crop_size: int = CROP_SIZE,
        crop: str = DEFAULT_CROP,
        lookahead: int = 0,
        detect_every: int = 3,
        max_gap: int = 10,
        smooth_window: int = 13,
        iou_threshold: float = 0.3,
    ) -> None:
        if detect_every < 1 or max_gap < detect_every - 1 or lookahead < 0:
            raise ValueError(
                f"need detect_every >= 1, max_gap >= detect_every - 1 and lookahead >= 0, got "
                f"detect_every={detect_every}, max_gap={max_gap}, lookahead={lookahead}"
            )
        if smooth_window < 1 or smooth_window % 2 == 0:
            raise ValueError(f"smooth_window must be odd and >= 1, got {smooth_window}")
        self.detector = make_detector(detector, detector_options)
        self.preset = crop_preset(crop)
        self.crop_size = crop_size
        self.lookahead = lookahead
        self.detect_every = detect_every
        self.max_gap = max_gap
        self.half_window = smooth_window // 2
        self.iou_threshold = iou_threshold
        self.config = {
            "detector": self.detector.describe(),
            "crop": self.preset.name,
            "crop_size": crop_size,
            "lookahead": lookahead,
            "detect_every": detect_every,
            "max_gap": max_gap,
            "smooth_window": smooth_window,
            "iou_threshold": iou_threshold,
        }
        self.reset()

    def reset(self) -> None:
        """Forget the track and the counts: the next frame starts a new video."""
        self.tracker = PrimaryTrack(iou_threshold=self.iou_threshold, max_gap=self.max_gap)
        self._buffer: deque[_Entry] = deque()
        self._history: deque[np.ndarray | None] = deque(maxlen=self.half_window)
        self._last_hit: tuple[int, np.ndarray] | None = None  # last emitted detection
        self._next_index = 0
        self._next_attempt = 0
        self._counts = {"n": 0, "present": 0, "detected": 0, "gap": 0, "longest_gap": 0}

    @property
    def stats(self) -> FaceStats:
        """Counts of the frames emitted so far (final once the video is flushed)."""
        c = self._counts
        return FaceStats(
            n_frames=c["n"],
            coverage=c["present"] / c["n"] if c["n"] else 0.0,
            longest_gap_frames=c["longest_gap"],
            detected_frames=c["detected"],
            interpolated_frames=c["present"] - c["detected"],
        )

    def push(self, frame: np.ndarray) -> list[FaceFrame]:
        """Add the next gray (H, W) uint8 frame; the frames whose output is now final."""
        if not isinstance(frame, np.ndarray) or frame.ndim != 2:
            got = f"{type(frame).__name__} {getattr(frame, 'shape', '')}"
            raise TypeError(
                f"face tracking takes gray (H, W) uint8 frames, got {got}; "
                "from a TimelineStream pass (frame for _, frame in timeline)"
            )
        entry = _Entry(self._next_index, frame)
        self._next_index += 1
        self._buffer.append(entry)
        if entry.index >= self._next_attempt:
            found = self._detect(entry)
            self._next_attempt = entry.index + (self.detect_every if found else 1)
        out = []
        while self._buffer and self._buffer[0].index + self.lookahead <= entry.index:
            out.append(self._emit())
        return out

    def flush(self) -> list[FaceFrame]:
        """The frames still waiting for their look-ahead (end of the video)."""
        return [self._emit() for _ in range(len(self._buffer))]

    def _detect(self, entry: _Entry) -> bool:
        """Detect on ``entry``; on a hit, interpolate the buffered part of the gap before it."""
        entry.attempted = True
        joins = self.tracker.alive(entry.index)
        previous, previous_box = self.tracker.last_index, self.tracker.last_box
        box = self.tracker.choose(entry.index, self._find(entry))
        if box is None:
            if joins:
                self._backfill(previous, entry.index)
            return False
        entry.box, entry.detected = box, True
        if joins:
            between = [e for e in self._buffer if previous < e.index < entry.index]
            weights = [(e.index - previous) / (entry.index - previous) for e in between]
            for gap_entry, gap_box in zip(
                between, interpolate_boxes(previous_box, box, weights), strict=True
            ):
                gap_entry.box = gap_box
        return True

    def _find(self, entry: _Entry) -> np.ndarray:
        """Detections on a frame, searched near the tracked face first while it is alive."""
        near = self.tracker.last_box if self.tracker.alive(entry.index) else None
        return self.detector.detect(entry.frame, near=near)

    def _backfill(self, hit: int, miss: int) -> None:
        """After a miss, detect on the buffered skipped frames since the last hit.

        So the face's last frame before a gap is found exactly, not only to within
        ``detect_every`` frames (only frames still within the look-ahead can be).
        """
        for entry in self._buffer:
            if hit < entry.index < miss and not entry.attempted:
                entry.attempted = True
                box = self.tracker.choose(entry.index, self._find(entry))
                if box is None:
                    return
                entry.box, entry.detected = box, True

    def _hold(self) -> np.ndarray | None:
        """The box a frame without detection keeps: the last hit's, unless the gap is long.

        The gap runs from the last emitted hit to the next buffered hit or, without one,
        past the newest frame seen; longer than ``max_gap``: blank.
        """
        if self._last_hit is None:
            return None
        hit_index, hit_box = self._last_hit
        later = [e.index for e in self._buffer if e.detected]
        gap_end = later[0] if later else self._next_index
        return None if gap_end - hit_index - 1 > self.max_gap else hit_box

    def _emit(self) -> FaceFrame:
        """Hold, smooth, crop and count the oldest buffered frame, then forget its pixels."""
        entry = self._buffer.popleft()
        if entry.box is None:
            entry.box = self._hold()
        if entry.detected:
            self._last_hit = (entry.index, entry.box)
        self._count(entry)
        if entry.box is None:
            self._history.append(None)
            return FaceFrame(entry.index, blank_crop(self.crop_size), False, None)
        reach = min(self.lookahead, self.half_window)
        before = _run_boxes(reversed(self._history))
        after = _run_boxes(later.box for later in islice(self._buffer, reach))
        self._history.append(entry.box)
        smoothed = median_box(np.stack([entry.box, *before, *after]))
        crop_box = preset_crop_box(smoothed, self.preset, self.detector.name)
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


class FaceCropStream:
    """Iterable of :class:`FaceFrame`, one per input frame; ``stats`` after exhaustion.

    Options are those of :class:`FaceTracker`.
    """

    def __init__(self, frames: Iterable[np.ndarray], **options: Any) -> None:
        self.frames = frames
        self.tracker = FaceTracker(**options)
        self.config = self.tracker.config
        self.timeline: TimelineStream | None = None  # set by crop_video_faces
        self._started = False

    @property
    def stats(self) -> FaceStats:
        """Counts so far (final once the stream is exhausted)."""
        return self.tracker.stats

    def __iter__(self) -> Iterator[FaceFrame]:
        if self._started:
            raise RuntimeError("a FaceCropStream can be iterated only once; create a new one")
        self._started = True
        return self._generate()

    def _generate(self) -> Iterator[FaceFrame]:
        for frame in self.frames:
            yield from self.tracker.push(frame)
        yield from self.tracker.flush()


def iter_face_crops(
    frames: Iterable[np.ndarray],
    detector: str | FaceDetector = "haar",
    detector_options: dict[str, Any] | None = None,
    crop_size: int = CROP_SIZE,
    **options: Any,
) -> FaceCropStream:
    """Stream one :class:`FaceFrame` per gray frame; see :class:`FaceTracker` options."""
    return FaceCropStream(
        frames, detector=detector, detector_options=detector_options, crop_size=crop_size,
        **options,
    )


def crop_video_faces(
    path: str | Path,
    fps: float | Fraction = 25.0,
    n_frames: int | None = None,
    detector: str | FaceDetector = "haar",
    detector_options: dict[str, Any] | None = None,
    crop_size: int = CROP_SIZE,
    start_s: float | None = None,
    **options: Any,
) -> FaceCropStream:
    """Face crops of a video on its ``fps`` timeline; ``.timeline.stats`` has decode counts.

    ``start_s`` is the file time that becomes t = 0 (see ``TimelineStream``); the
    build passes the video's start time plus its A/V shift.
    """
    timeline = TimelineStream(path, fps=fps, n_frames=n_frames, gray=True, start_s=start_s)
    stream = iter_face_crops(
        (frame for _, frame in timeline), detector, detector_options, crop_size, **options
    )
    stream.timeline = timeline
    return stream
