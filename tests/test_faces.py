"""Face pipeline: detectors, tracking, gap interpolation, smoothing, crops and masks."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_video import expected_sources, write_gray_video

from vapdata.faces import (
    DETECTORS,
    MISSING_VALUE,
    DetectorError,
    FaceDetector,
    FaceStats,
    crop_video_faces,
    iter_face_crops,
    make_detector,
    register_detector,
)
from vapdata.faces.crop import crop_square, square_crop_box
from vapdata.media.video import iter_timeline_frames

HEIGHT, WIDTH = 120, 160


def marked_frames(n: int) -> list[np.ndarray]:
    """Small gray frames whose first pixel holds their index (read by ScriptedDetector)."""
    frames = []
    for index in range(n):
        frame = np.full((HEIGHT, WIDTH), 90, np.uint8)
        frame[0, 0] = index
        frames.append(frame)
    return frames


def moving_box(index: int) -> list[float]:
    """The scripted face: 40 px wide, moving right by 1 px per frame."""
    x0 = 20.0 + index
    return [x0, 30.0, x0 + 40.0, 70.0, 1.0]


class ScriptedDetector(FaceDetector):
    """Returns scripted full-frame boxes per frame index; records the frames it was asked."""

    name = "scripted"

    def __init__(self, boxes_for=None, **kwargs) -> None:
        super().__init__(**kwargs)
        self._boxes_for = boxes_for or (lambda index: [moving_box(index)])
        self.calls: list[int] = []

    def detect(self, frame: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        index = int(frame[0, 0])
        self.calls.append(index)
        return np.asarray(self._boxes_for(index), np.float32).reshape(-1, 5)

    def _detect(self, small, sizes):
        raise AssertionError("not reached: detect() is scripted")


class BrightSquareDetector(FaceDetector):
    """Finds the bounding box of bright pixels, in whatever image the base class gives it."""

    def _detect(self, small: np.ndarray, sizes) -> np.ndarray:
        ys, xs = np.nonzero(small > 200)
        if len(xs) == 0:
            return np.zeros((0, 5))
        return np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1, 1.0]])


def hidden(frames_without_face: set[int]):
    """A script where the moving face is missing on the given frames."""
    return lambda index: [] if index in frames_without_face else [moving_box(index)]


def run(detector: FaceDetector, n: int, **options):
    stream = iter_face_crops(marked_frames(n), detector=detector, **options)
    return list(stream), stream.stats


def test_detects_every_kth_frame_and_interpolates_between():
    detector = ScriptedDetector()
    out, stats = run(detector, 40, detect_every=4)
    assert detector.calls == [*range(0, 40, 4), 39]
    assert all(f.present for f in out) and stats.coverage == 1.0
    assert [f.index for f in out] == list(range(40))
    assert stats.detected_frames == 11 and stats.interpolated_frames == 29
    for frame in out:  # the motion is linear, so interpolation + median are exact
        assert frame.box == pytest.approx(tuple(moving_box(frame.index)[:4]), abs=1e-6)


def test_short_gap_interpolated_long_gap_masked():
    short, long_ = set(range(10, 16)), set(range(40, 60))
    out, stats = run(ScriptedDetector(hidden(short | long_)), 80, detect_every=1, max_gap=10)
    present = [f.present for f in out]
    assert all(present[10:16]) and not any(f.detected for f in out[10:16])
    assert out[12].box == pytest.approx(tuple(moving_box(12)[:4]), abs=1e-6)
    assert present[40:60] == [False] * 20
    assert all(present[:40]) and all(present[60:])
    for frame in out[40:60]:
        assert frame.box is None and frame.crop.shape == (112, 112)
        assert (frame.crop == MISSING_VALUE).all()
    assert stats.longest_gap_frames == 20
    assert stats.coverage == pytest.approx(60 / 80)
    assert stats.detected_frames == 80 - 26 and stats.interpolated_frames == 6


def test_gap_edges_exact_with_sparse_detection():
    gone = set(range(23, 40))  # longer than max_gap; edges off the detection grid (0, 5, ...)
    out, _ = run(ScriptedDetector(hidden(gone)), 60, detect_every=5, max_gap=10)
    assert [f.index for f in out if not f.present] == sorted(gone)


def test_primary_track_ignores_other_and_spurious_boxes():
    def script(index: int):
        if 20 <= index < 25:  # the face is missed; a false positive elsewhere
            return [[120, 80, 140, 100, 1]]
        return [[120, 80, 135, 95, 1], moving_box(index)]  # a smaller second "face"

    out, stats = run(ScriptedDetector(script), 50, detect_every=1)
    assert stats.coverage == 1.0
    for frame in out:
        assert frame.box == pytest.approx(tuple(moving_box(frame.index)[:4]), abs=1e-6)


def test_median_smoothing_removes_a_one_frame_jump():
    def script(index: int):
        box = moving_box(index)
        if index == 15:
            box = [box[0] + 30, box[1], box[2] + 30, box[3], 1]  # still overlaps the track
        return [box]

    out, _ = run(ScriptedDetector(script), 30, detect_every=1, iou_threshold=0.1)
    assert out[15].box == pytest.approx(tuple(moving_box(15)[:4]), abs=1.01)
    assert out[15].detected


def test_look_ahead_is_bounded():
    pulled = []

    def source():
        for frame in marked_frames(200):
            pulled.append(1)
            yield frame

    gone = set(range(50, 120))
    stream = iter_face_crops(source(), detector=ScriptedDetector(hidden(gone)), max_gap=10)
    worst = max(len(pulled) - face.index for face in stream)
    assert worst <= 10 + 13 // 2 + 2
    assert len(pulled) == 200 and stream.stats.n_frames == 200


def test_detector_maps_boxes_back_to_the_full_frame():
    frame = np.full((1080, 1920), 50, np.uint8)
    frame[300:600, 900:1200] = 255  # a 300 px "face"
    detector = BrightSquareDetector(long_side=320, track_face_px=60)
    truth = np.array([900, 300, 1200, 600])
    assert detector.detect(frame)[0, :4] == pytest.approx(truth, abs=7)  # whole frame, 1/6
    near = np.array([880.0, 310.0, 1170.0, 600.0])  # last box of the track: 1/5 in a crop
    assert detector.detect(frame, near=near)[0, :4] == pytest.approx(truth, abs=6)
    far = np.array([100.0, 100.0, 400.0, 400.0])  # nothing there: falls back to the frame
    assert detector.detect(frame, near=far)[0, :4] == pytest.approx(truth, abs=7)


def test_crop_is_the_box_region_resized():
    frame = np.tile(np.arange(WIDTH, dtype=np.uint8), (HEIGHT, 1))
    box = np.array([30.0, 20.0, 86.0, 76.0])  # 56 px square
    crop_box = square_crop_box(box, margin=0.5)  # 112 px square around the same centre
    assert crop_box == pytest.approx((2.0, -8.0, 114.0, 104.0))
    crop = crop_square(frame, crop_box, 112)
    assert (crop[8:, :] == frame[0:104, 2:114]).all()
    assert (crop[:8] == MISSING_VALUE).all()  # above the frame: grey, not zero


def test_a_large_crop_matches_an_area_resize_of_the_same_square():
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (1080, 1920), dtype=np.uint8), (0, 0), 6)
    crop_box = (600.3, 150.8, 1262.1, 812.6)  # 662 px -> 660 (5 x 132) around the centre
    crop = crop_square(frame, crop_box, 112)
    direct = cv2.resize(frame[152:812, 601:1261], (112, 112), interpolation=cv2.INTER_AREA)
    difference = np.abs(crop.astype(int) - direct)
    assert difference.mean() < 0.5 and difference.max() <= 3


def test_warning_on_low_coverage():
    low = FaceStats(
        n_frames=100, coverage=0.5, longest_gap_frames=40, detected_frames=50, interpolated_frames=0
    )
    message = low.warning(threshold=0.9)
    assert "50.0%" in message and "40" in message
    assert FaceStats(100, 0.95, 2, 95, 0).warning(0.9) is None
    assert FaceStats(0, 0.0, 0, 0, 0).warning() is not None


def test_detector_errors_are_clear():
    with pytest.raises(DetectorError, match="available: .*haar"):
        make_detector("s3fd")
    with pytest.raises(DetectorError, match="no option.*min_neighbours.*accepted.*min_neighbors"):
        make_detector("haar", {"min_neighbours": 3})
    with pytest.raises(DetectorError, match="model_path"):
        make_detector("yunet")
    with pytest.raises(DetectorError, match="not found"):
        make_detector("yunet", {"model_path": "/nonexistent/yunet.onnx"})
    with pytest.raises(DetectorError, match="cascade"):
        make_detector("haar", {"cascade": "no_such_cascade.xml"})
    with pytest.raises(DetectorError, match="instance"):
        make_detector(ScriptedDetector(), {"long_side": 100})
    with pytest.raises(ValueError, match="gray"):
        make_detector("haar").detect(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(TypeError, match="for _, frame in timeline"):
        list(iter_face_crops(enumerate(marked_frames(3)), detector=ScriptedDetector()))


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is not None, reason="mediapipe installed")
def test_mediapipe_missing_says_how_to_install():
    with pytest.raises(DetectorError, match=r"mmvap\[mediapipe\]"):
        make_detector("mediapipe")


def test_registered_detector_by_name(monkeypatch):
    monkeypatch.setattr("vapdata.faces.detectors.DETECTORS", dict(DETECTORS))
    register_detector("scripted", ScriptedDetector)
    detector = make_detector("scripted", {"long_side": 200})
    assert isinstance(detector, ScriptedDetector) and detector.long_side == 200
    assert detector.describe()["name"] == "scripted"
    haar = json.loads(json.dumps(make_detector("haar", {"min_neighbors": 4}).describe()))
    assert haar["name"] == "haar" and haar["min_neighbors"] == 4


# --- real faces (GRID) ---------------------------------------------------------------


def grid_clips(grid_dir: Path) -> list[Path]:
    clips = sorted(grid_dir.glob("*.mpg"))
    if not clips:
        pytest.skip("no GRID clips")
    return clips


def full_frame_face(cascade: cv2.CascadeClassifier, frame: np.ndarray) -> np.ndarray | None:
    """Largest Haar face on the full-resolution frame, as (cx, cy, side)."""
    faces = cascade.detectMultiScale(frame, 1.05, 5, minSize=(40, 40))
    if len(faces) == 0:
        return None
    x, y, w, h = max(faces, key=lambda f: f[2] * f[3])
    return np.array([x + w / 2, y + h / 2, max(w, h)])


def test_grid_face_found_and_crop_centred(grid_dir):
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    for clip in grid_clips(grid_dir):
        frames = {i: f for i, f in iter_timeline_frames(clip) if i % 15 == 7}
        stream = crop_video_faces(clip)
        faces = list(stream)
        assert stream.stats.coverage >= 0.95, clip.name
        assert stream.stats.n_frames == stream.timeline.stats.emitted
        checked = 0
        for face in faces:
            if face.index not in frames:
                continue
            reference = full_frame_face(cascade, frames[face.index])
            assert reference is not None and face.present
            x0, y0, x1, y1 = face.crop_box
            bx0, by0, bx1, by1 = face.box
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            assert centre == pytest.approx([(bx0 + bx1) / 2, (by0 + by1) / 2], abs=0.5)
            assert np.abs(centre - reference[:2]).max() <= 6, (clip.name, face.index)
            assert 0.5 <= reference[2] / (x1 - x0) <= 0.85  # the face fills most of the crop
            in_crop = full_frame_face(cascade, face.crop)  # the crop shows a centred face
            assert in_crop is not None
            assert np.abs(in_crop[:2] - 56).max() <= 8 and in_crop[2] >= 56
            checked += 1
        assert checked == len(frames)


def test_grid_face_hidden_is_masked(grid_dir):
    clip = grid_clips(grid_dir)[0]
    frames = [f.copy() for _, f in iter_timeline_frames(clip)]
    hide = range(30, 50)  # 20 frames, longer than max_gap
    for index in hide:
        frames[index][:] = MISSING_VALUE  # the person leaves: an empty grey frame
    out = list(iter_face_crops(frames))
    assert [f.index for f in out if not f.present] == list(hide)
    assert all((f.crop == MISSING_VALUE).all() for f in out if not f.present)
    assert all(f.crop.std() > 10 for f in out if f.present)


def test_grid_face_hidden_in_a_30fps_video(grid_dir, tmp_path):
    clip = grid_clips(grid_dir)[1]
    frames = [f.copy() for _, f in iter_timeline_frames(clip)][:60]  # 60 frames, 2 s at 30 fps
    hidden_sources = range(20, 44)
    for index in hidden_sources:
        frames[index][:] = MISSING_VALUE
    times = [round(k * 1000 / 30) for k in range(60)]
    stream = crop_video_faces(write_gray_video(tmp_path / "v30.mkv", frames, times))
    faces = list(stream)
    shown = expected_sources(times, 50)  # which source frame each 25 fps frame shows
    assert len(faces) == 50 and stream.timeline.stats.dropped == 10
    assert [f.present for f in faces] == [k not in hidden_sources for k in shown]
