"""Pluggable face detectors: OpenCV Haar (default), MediaPipe (optional extra), YuNet.

Every detector takes a grayscale uint8 frame at full resolution and returns an
``(N, 5)`` float array of ``x0, y0, x1, y1, score`` in full-frame pixels. Detection runs
on a copy area-averaged by the whole factor that brings its long side closest to, and not
below, ``long_side`` pixels (never upscaled; 1080p -> 320x180): face boxes of a
talking-head video are large, and a 1080p frame costs ~30x more. Whole factors use
OpenCV's fast area path, several times cheaper than a fractional one.

Add your own by subclassing :class:`FaceDetector` and either passing an instance to
``iter_face_crops(detector=...)`` or registering it with :func:`register_detector`.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vapdata.errors import ConfigError
from vapdata.faces.crop import shrink_by

NO_BOXES = np.zeros((0, 5), np.float32)


class DetectorError(ConfigError):
    """A detector cannot be made: unknown name, bad option, missing model or extra."""


class FaceDetector(ABC):
    """Base class: downscale, detect on the small frame, map boxes back to full size.

    With ``near`` (the tracked face's last box) detection first runs only in a square of
    ``search_scale`` x the face size around it, scaled so the face is about
    ``track_face_px`` pixels, for faces of 0.6-1.6x that size: several times cheaper
    than the whole frame. Nothing found there: the whole frame is searched.
    """

    name = "custom"

    def __init__(
        self, long_side: int = 320, search_scale: float = 2.0, track_face_px: int = 48
    ) -> None:
        if long_side < 32 or track_face_px < 24:
            raise DetectorError(
                f"need long_side >= 32 and track_face_px >= 24 pixels, "
                f"got {long_side} and {track_face_px}"
            )
        self.long_side = long_side
        self.search_scale = search_scale
        self.track_face_px = track_face_px

    def detect(self, frame: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        """Faces in a gray uint8 frame as ``(N, 5)``: x0, y0, x1, y1, score (full-frame px)."""
        if frame.ndim != 2:
            raise ValueError(f"face detection needs a gray (H, W) frame, got shape {frame.shape}")
        if near is not None:
            boxes = self._detect_near(frame, near)
            if len(boxes):
                return boxes
        return self._detect_scaled(frame, self.long_side / max(frame.shape), None)

    def _detect_near(self, frame: np.ndarray, box: np.ndarray) -> np.ndarray:
        """Faces of about the size of ``box`` in a search square around it."""
        side = max(box[2] - box[0], box[3] - box[1], 1.0)
        cx, cy, half = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, side * self.search_scale / 2
        x0, y0 = max(0, int(cx - half)), max(0, int(cy - half))
        x1, y1 = min(frame.shape[1], int(cx + half) + 1), min(frame.shape[0], int(cy + half) + 1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return NO_BOXES
        sizes = (0.6 * side, 1.6 * side)
        boxes = self._detect_scaled(frame[y0:y1, x0:x1], self.track_face_px / side, sizes)
        boxes[:, [0, 2]] += x0
        boxes[:, [1, 3]] += y0
        return boxes

    def _detect_scaled(
        self, image: np.ndarray, scale: float, sizes: tuple[float, float] | None
    ) -> np.ndarray:
        """Detect on ``image`` shrunk by about ``scale``; boxes in ``image`` pixels.

        The image is area-averaged by the whole factor ``floor(1 / scale)`` (never
        enlarged), OpenCV's fast path, so it ends up at least as large as asked.
        """
        factor = max(1, int(1.0 / scale + 1e-9))
        small = shrink_by(image, factor) if factor > 1 else image
        scale = 1.0 / factor
        if sizes is not None:
            sizes = (sizes[0] * scale, sizes[1] * scale)
        boxes = np.asarray(self._detect(small, sizes), np.float32).reshape(-1, 5)
        if sizes is not None and len(boxes):
            side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
            boxes = boxes[(side >= sizes[0]) & (side <= sizes[1])]
        boxes[:, :4] /= scale
        return boxes

    @abstractmethod
    def _detect(self, small: np.ndarray, sizes: tuple[float, float] | None) -> np.ndarray:
        """Faces in the downscaled gray image, ``(N, 5)`` in its pixels.

        ``sizes``: the expected (min, max) face side in those pixels, when known; a
        detector may use it to search fewer scales (results are filtered by it anyway).
        """

    def describe(self) -> dict[str, Any]:
        """Name and settings, for provenance in build outputs."""
        settings = {k: v for k, v in vars(self).items() if not k.startswith("_")}
        return {"name": self.name, **{k: _plain(v) for k, v in settings.items()}}


def _plain(value: Any) -> Any:
    """A JSON-friendly version of a setting (paths as strings)."""
    return str(value) if isinstance(value, Path) else value


class HaarDetector(FaceDetector):
    """OpenCV's frontal-face Haar cascade; score = number of merged neighbour hits."""

    name = "haar"

    def __init__(
        self,
        long_side: int = 320,
        cascade: str = "haarcascade_frontalface_default.xml",
        scale_factor: float = 1.1,
        min_neighbors: int = 5,
        min_face: float = 0.1,
        search_scale: float = 2.0,
        track_face_px: int = 48,
    ) -> None:
        super().__init__(long_side, search_scale, track_face_px)
        path = Path(cascade)
        if not path.is_file():
            path = Path(cv2.data.haarcascades) / cascade
        self._cascade = cv2.CascadeClassifier(str(path))
        if self._cascade.empty():
            raise DetectorError(
                f"Haar cascade {cascade!r} not found or unreadable (looked in "
                f"{cv2.data.haarcascades}); opencv-python-headless must be < 5"
            )
        self.cascade = cascade
        self.scale_factor = scale_factor
        self.min_neighbors = min_neighbors
        self.min_face = min_face  # smallest face side, as a fraction of the frame's short side

    def _detect(self, small: np.ndarray, sizes: tuple[float, float] | None) -> np.ndarray:
        if sizes is None:
            low, high = max(1, int(self.min_face * min(small.shape))), max(small.shape)
        else:
            low, high = int(sizes[0]), int(np.ceil(sizes[1]))
        rects, hits = self._cascade.detectMultiScale2(
            small,
            scaleFactor=self.scale_factor,
            minNeighbors=self.min_neighbors,
            minSize=(low, low),
            maxSize=(high, high),
        )
        if len(rects) == 0:
            return NO_BOXES
        rects = np.asarray(rects, np.float32)
        return np.column_stack([rects[:, :2], rects[:, :2] + rects[:, 2:], np.asarray(hits)])


class MediaPipeDetector(FaceDetector):
    """MediaPipe BlazeFace (``pip install 'mmvap[mediapipe]'``; mediapipe <= 0.10.21)."""

    name = "mediapipe"

    def __init__(
        self,
        long_side: int = 320,
        model_selection: int = 1,
        min_confidence: float = 0.5,
        search_scale: float = 2.0,
        track_face_px: int = 48,
    ) -> None:
        super().__init__(long_side, search_scale, track_face_px)
        try:
            import mediapipe
        except ImportError as exc:
            raise DetectorError(
                "detector 'mediapipe' needs the optional extra: pip install 'mmvap[mediapipe]' "
                "(mediapipe <= 0.10.21 bundles the BlazeFace models and needs numpy < 2); "
                "or use detector='haar' or 'yunet'"
            ) from exc
        self.model_selection = model_selection
        self.min_confidence = min_confidence
        self._model = mediapipe.solutions.face_detection.FaceDetection(
            model_selection=model_selection, min_detection_confidence=min_confidence
        )

    def _detect(self, small: np.ndarray, sizes: tuple[float, float] | None) -> np.ndarray:
        result = self._model.process(cv2.cvtColor(small, cv2.COLOR_GRAY2RGB))
        height, width = small.shape
        boxes = []
        for detection in result.detections or []:
            rel = detection.location_data.relative_bounding_box
            x0, y0 = rel.xmin * width, rel.ymin * height
            boxes.append(
                [x0, y0, x0 + rel.width * width, y0 + rel.height * height, detection.score[0]]
            )
        return np.asarray(boxes, np.float32) if boxes else NO_BOXES


class YuNetDetector(FaceDetector):
    """OpenCV's YuNet CNN (cv2.FaceDetectorYN) with a user-supplied ``.onnx`` model."""

    name = "yunet"

    def __init__(
        self,
        model_path: str | Path | None = None,
        long_side: int = 320,
        score_threshold: float = 0.6,
        nms_threshold: float = 0.3,
        top_k: int = 50,
        search_scale: float = 2.0,
        track_face_px: int = 48,
    ) -> None:
        super().__init__(long_side, search_scale, track_face_px)
        if model_path is None:
            raise DetectorError(
                "detector 'yunet' needs a model file: pass detector_options={'model_path': "
                "'.../face_detection_yunet_2023mar.onnx'} (from the opencv_zoo repository)"
            )
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise DetectorError(f"YuNet model not found: {self.model_path}")
        self.score_threshold = score_threshold
        self.nms_threshold = nms_threshold
        self.top_k = top_k
        try:
            self._model = cv2.FaceDetectorYN.create(
                str(self.model_path), "", (320, 320), score_threshold, nms_threshold, top_k
            )
        except cv2.error as exc:
            raise DetectorError(f"cannot load YuNet model {self.model_path}: {exc}") from exc
        self._input_size: tuple[int, int] | None = None

    def _detect(self, small: np.ndarray, sizes: tuple[float, float] | None) -> np.ndarray:
        size = (small.shape[1], small.shape[0])
        if size != self._input_size:
            self._model.setInputSize(size)
            self._input_size = size
        _, faces = self._model.detect(cv2.cvtColor(small, cv2.COLOR_GRAY2BGR))
        if faces is None:
            return NO_BOXES
        x0y0, wh = faces[:, :2], faces[:, 2:4]
        return np.column_stack([x0y0, x0y0 + wh, faces[:, -1]])


DetectorFactory = Callable[..., FaceDetector]
DETECTORS: dict[str, DetectorFactory] = {
    "haar": HaarDetector,
    "mediapipe": MediaPipeDetector,
    "yunet": YuNetDetector,
}


def register_detector(name: str, factory: DetectorFactory) -> None:
    """Make ``detector=name`` build ``factory(**detector_options)``."""
    DETECTORS[name] = factory


def _check_options(name: str, factory: DetectorFactory, options: dict[str, Any]) -> None:
    """Raise a DetectorError naming unknown options and the accepted ones."""
    parameters = inspect.signature(factory).parameters
    if any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        return
    unknown = sorted(set(options) - set(parameters))
    if unknown:
        raise DetectorError(
            f"detector {name!r} has no option(s) {', '.join(unknown)}; "
            f"accepted: {', '.join(parameters) or 'none'}"
        )


def make_detector(
    detector: str | FaceDetector = "haar", options: dict[str, Any] | None = None
) -> FaceDetector:
    """A detector from its registered name and options, or the given instance as is."""
    if isinstance(detector, FaceDetector):
        if options:
            raise DetectorError("detector_options apply to a detector name, not an instance")
        return detector
    if detector not in DETECTORS:
        raise DetectorError(
            f"unknown face detector {detector!r}; available: {', '.join(sorted(DETECTORS))}"
        )
    options = dict(options or {})
    factory = DETECTORS[detector]
    _check_options(detector, factory, options)
    return factory(**options)
