"""Face pipeline: detectors, tracking, gap interpolation, smoothing, crops and masks."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import expected_sources, tool_module, write_gray_video

from vapdata.build.config import BuildConfig, BuildConfigFile
from vapdata.faces import (
    CROP_PRESETS,
    DETECTORS,
    MISSING_VALUE,
    CropPreset,
    DetectorError,
    FaceDetector,
    FaceStats,
    LiveFaceTracker,
    crop_video_faces,
    iter_face_crops,
    make_detector,
    mouth_region,
    mouth_roi,
    preset_crop_box,
    register_detector,
)
from vapdata.faces.crop import S3FD_CALIBRATION, crop_square
from vapdata.media.video import TimelineStream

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


def held(index: int, every: int) -> tuple[float, ...]:
    """The box a causal track shows on a skipped frame: the last detection's."""
    return tuple(moving_box(index - index % every)[:4])


def test_causal_detects_every_kth_frame_and_holds_between():
    detector = ScriptedDetector()
    out, stats = run(detector, 40, detect_every=4, smooth_window=1)
    assert detector.calls == list(range(0, 40, 4))
    assert all(f.present for f in out) and stats.coverage == 1.0
    assert [f.index for f in out] == list(range(40))
    assert stats.detected_frames == 10 and stats.interpolated_frames == 30
    for frame in out:
        assert frame.box == pytest.approx(held(frame.index, 4), abs=1e-6)


def test_look_ahead_interpolates_between_detections():
    out, _ = run(ScriptedDetector(), 40, detect_every=4, smooth_window=1, lookahead=18)
    for frame in out[:37]:  # the motion is linear, so interpolation is exact
        assert frame.box == pytest.approx(tuple(moving_box(frame.index)[:4]), abs=1e-6)
    for frame in out[37:]:  # no later detection: held
        assert frame.box == pytest.approx(held(frame.index, 4), abs=1e-6)


def test_causal_short_gap_held_long_gap_blank_after_max_gap():
    short, long_ = set(range(10, 16)), set(range(40, 60))
    out, stats = run(ScriptedDetector(hidden(short | long_)), 80, detect_every=1, max_gap=10,
                     smooth_window=1)
    present = [f.present for f in out]
    assert all(present[10:16]) and not any(f.detected for f in out[10:16])
    assert all(f.box == pytest.approx(tuple(moving_box(9)[:4])) for f in out[10:16])
    assert present[40:50] == [True] * 10 and present[50:60] == [False] * 10
    assert all(present[:40]) and all(present[60:])
    for frame in out[50:60]:
        assert frame.box is None and frame.crop_box is None and frame.crop.shape == (112, 112)
        assert (frame.crop == MISSING_VALUE).all()
    assert stats.longest_gap_frames == 10
    assert stats.detected_frames == 80 - 26 and stats.interpolated_frames == 16


def test_look_ahead_interpolates_short_gaps_and_blanks_long_ones():
    short, long_ = set(range(10, 16)), set(range(40, 60))
    out, stats = run(ScriptedDetector(hidden(short | long_)), 80, detect_every=1, max_gap=10,
                     smooth_window=1, lookahead=18)
    present = [f.present for f in out]
    assert out[12].box == pytest.approx(tuple(moving_box(12)[:4]), abs=1e-6)
    assert present[40:60] == [False] * 20 and all(present[:40]) and all(present[60:])
    assert stats.longest_gap_frames == 20 and stats.coverage == pytest.approx(60 / 80)


def test_gap_edges_with_sparse_detection():
    gone = set(range(23, 40))  # longer than max_gap; edges off the detection grid (0, 5, ...)
    out, _ = run(ScriptedDetector(hidden(gone)), 60, detect_every=5, max_gap=10, lookahead=18)
    assert [f.index for f in out if not f.present] == sorted(gone)  # skipped frames backfilled
    out, _ = run(ScriptedDetector(hidden(gone)), 60, detect_every=5, max_gap=10)
    assert [f.index for f in out if not f.present] == list(range(31, 40))  # held 10 after 20


def test_primary_track_ignores_other_and_spurious_boxes():
    def script(index: int):
        if 20 <= index < 25:  # the face is missed; a false positive elsewhere
            return [[120, 80, 140, 100, 1]]
        return [[120, 80, 135, 95, 1], moving_box(index)]  # a smaller second "face"

    out, stats = run(ScriptedDetector(script), 50, detect_every=1, smooth_window=1)
    assert stats.coverage == 1.0
    for frame in out:
        truth = moving_box(19 if 20 <= frame.index < 25 else frame.index)
        assert frame.box == pytest.approx(tuple(truth[:4]), abs=1e-6)


def test_trailing_median_removes_a_one_frame_jump():
    def script(index: int):
        box = moving_box(index)
        if index == 15:
            box = [box[0] + 30, box[1], box[2] + 30, box[3], 1]  # still overlaps the track
        return [box]

    out, _ = run(ScriptedDetector(script), 30, detect_every=1, iou_threshold=0.1)
    assert out[15].detected
    assert out[15].box == pytest.approx(tuple(moving_box(12)[:4]), abs=1.01)  # 7 trailing boxes


@pytest.mark.parametrize("lookahead", [0, 5, 18])
def test_look_ahead_is_bounded(lookahead):
    pulled = []

    def source():
        for frame in marked_frames(200):
            pulled.append(1)
            yield frame

    gone = set(range(50, 120))
    stream = iter_face_crops(
        source(), detector=ScriptedDetector(hidden(gone)), max_gap=10, lookahead=lookahead
    )
    lags = [len(pulled) - face.index for face in stream]
    assert max(lags[:-lookahead or None]) == lookahead + 1
    assert len(pulled) == 200 and stream.stats.n_frames == 200


def face_outputs(faces, n: int) -> list:
    """What the shards keep of the first ``n`` face frames: mask, crop box and crop."""
    return [(f.present, f.crop_box, f.crop.tobytes()) for f in faces[:n]]


@pytest.mark.parametrize("lookahead", [0, 7])
def test_truncating_the_video_leaves_earlier_frames_unchanged(lookahead):
    gone = set(range(20, 26)) | set(range(40, 62))
    options = {"detect_every": 3, "lookahead": lookahead}
    full, _ = run(ScriptedDetector(hidden(gone)), 90, **options)
    for end in (22, 45, 55, 70):
        cut, _ = run(ScriptedDetector(hidden(gone)), end, **options)
        kept = end - lookahead
        assert face_outputs(cut, kept) == face_outputs(full, kept), end


def test_causal_frames_differ_from_look_ahead_only_near_gaps():
    gone = set(range(40, 62))
    causal, _ = run(ScriptedDetector(hidden(gone)), 90, detect_every=1, smooth_window=1)
    ahead, _ = run(ScriptedDetector(hidden(gone)), 90, detect_every=1, smooth_window=1,
                   lookahead=18)
    differ = [i for i in range(90) if causal[i].present != ahead[i].present]
    assert differ == list(range(40, 50))  # the causal track holds the face 10 frames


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
    double = CropPreset("double", 2.0, 0.0, False, 0.5, 0.5, 0.2)
    crop_box = preset_crop_box(box, double)  # 112 px square around the same centre
    assert crop_box == pytest.approx((2.0, -8.0, 114.0, 104.0))
    crop = crop_square(frame, crop_box, 112)
    assert (crop[8:, :] == frame[0:104, 2:114]).all()
    assert (crop[:8] == MISSING_VALUE).all()  # above the frame: grey, not zero


def test_preset_crop_boxes_of_known_boxes():
    square, tall = np.array([100.0, 100.0, 200.0, 200.0]), np.array([120.0, 100.0, 180.0, 200.0])
    # TalkNet: [y - 0.3 bs, y + 1.1 bs] x [x - 0.7 bs, x + 0.7 bs] of an S3FD box, bs = 50
    assert preset_crop_box(square, "talknet", "s3fd") == pytest.approx((115, 135, 185, 205))
    assert preset_crop_box(tall, "talknet", "s3fd") == pytest.approx((115, 135, 185, 205))
    assert preset_crop_box(square, "box", "haar") == pytest.approx((100, 100, 200, 200))
    assert preset_crop_box(tall, "box") == pytest.approx((100, 100, 200, 200))
    assert preset_crop_box(square, "head", "haar") == pytest.approx((75, 75, 225, 225))
    haar = S3FD_CALIBRATION["haar"]  # a Haar box is first mapped to the S3FD-like box
    side, cx, cy = 100 * haar.scale, 150 + 100 * haar.dx, 150 + 100 * haar.dy
    expected = (cx - 0.35 * side, cy - 0.15 * side, cx + 0.35 * side, cy + 0.55 * side)
    assert preset_crop_box(square, "talknet", "haar") == pytest.approx(expected)
    assert preset_crop_box(square, "talknet", "custom") == preset_crop_box(square, "talknet", "s3fd")
    with pytest.raises(ValueError, match="talknet, box, head"):
        preset_crop_box(square, "tight")


def test_mouth_region_cuts_the_presets_mouth_square():
    rng = np.random.default_rng(1)
    crops = rng.integers(0, 256, (2, 3, 112, 112), dtype=np.uint8)
    for preset in CROP_PRESETS:
        row, col, side = mouth_roi(preset)
        assert 0 < side <= 1 and side / 2 <= row <= 1 - side / 2 and side / 2 <= col <= 1 - side / 2
        mouths = mouth_region(crops, preset)
        assert mouths.shape == (2, 3, 88, 88) and mouths.dtype == np.uint8
        pixels = round(side * 112 * 88 / 96)
        top, left = round(row * 112 - pixels / 2), round(col * 112 - pixels / 2)
        patch = crops[1, 2, top : top + pixels, left : left + pixels]
        method = cv2.INTER_AREA if pixels > 88 else cv2.INTER_LINEAR
        assert (mouths[1, 2] == cv2.resize(patch, (88, 88), interpolation=method)).all()
    talknet, head = mouth_roi("talknet"), mouth_roi("head")
    assert talknet[2] > 2 * head[2]  # the TalkNet framing keeps the most mouth pixels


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


REFERENCE = Path(__file__).parent / "data" / "grid_face_oval.json"  # tools/calibrate_crops.py


def test_grid_talknet_crops_match_the_stored_calibration(grid_dir):
    """Haar crops frame the face as TalkNet's formula on the S3FD-like (face-oval) box."""
    reference = json.loads(REFERENCE.read_text())["boxes"]
    errors = {}  # per clip: centre x, centre y and side errors, in target sides
    for clip in grid_clips(grid_dir):
        stream = crop_video_faces(clip)  # defaults: haar, talknet, causal
        faces = list(stream)
        assert stream.stats.coverage >= 0.95, clip.name
        assert stream.stats.n_frames == stream.timeline.stats.emitted
        rows = []
        for index, oval in reference[clip.name].items():
            face = faces[int(index)]
            assert face.present and face.crop.std() > 10
            target = np.array(preset_crop_box(np.array(oval), "talknet", "s3fd"))
            got, side = np.array(face.crop_box), target[2] - target[0]
            centre_error = ((got[:2] + got[2:]) - (target[:2] + target[2:])) / 2 / side
            rows.append([*centre_error, (got[2] - got[0]) / side - 1])
        errors[clip.name] = np.array(rows)
    everything = np.concatenate(list(errors.values()))
    assert np.abs(np.median(everything, axis=0)).max() <= 0.015  # the stored calibration
    for name, rows in errors.items():  # talkers differ a little from the median talker
        assert np.abs(np.median(rows, axis=0)).max() <= 0.06, (name, np.median(rows, axis=0))
        assert np.abs(rows).max() <= 0.12, name


def test_grid_truncated_video_keeps_earlier_boxes_and_masks(grid_dir):
    clip = grid_clips(grid_dir)[2]
    full = list(crop_video_faces(clip))
    for end in (20, 51):
        cut = list(crop_video_faces(clip, n_frames=end))
        assert face_outputs(cut, end) == face_outputs(full, end)


def test_live_tracker_gives_the_builds_crops(grid_dir):
    clip = grid_clips(grid_dir)[0]
    frames = [f.copy() for _, f in TimelineStream(clip)]
    for index in range(30, 50):
        frames[index][:] = MISSING_VALUE  # the person leaves
    built = list(iter_face_crops(frames))
    live = LiveFaceTracker("haar", "talknet")
    for face, frame in zip(built, frames, strict=True):
        crop, present, box = live.update(frame)
        assert present == face.present and (crop == face.crop).all()
        if present:
            assert box == pytest.approx(face.crop_box, abs=1e-3)
        else:
            assert np.isnan(box).all() and box.shape == (4,)
    assert not all(f.present for f in built) and live.stats == built_stats(frames)
    bgr = cv2.cvtColor(frames[0], cv2.COLOR_GRAY2BGR)
    live.reset()
    crop, present, box = live.update(bgr)  # camera frames are BGR
    assert crop.shape == (112, 112) and present and np.isfinite(box).all()
    with pytest.raises(ValueError, match="look ahead"):
        LiveFaceTracker(lookahead=3)
    assert LiveFaceTracker(lookahead=0).config == LiveFaceTracker().config  # saying it is causal is fine


def test_live_tracker_from_a_build_config():
    config = BuildConfig(detector="haar", detector_options={"min_neighbors": 4}, crop="box", face_lookahead=18)
    live = LiveFaceTracker.from_build_config(config)
    assert live.config["crop"] == "box" and live.config["lookahead"] == 0
    assert live.config["detector"]["min_neighbors"] == 4
    stamp = {"format_version": 1, "tool_version": "0.0"}  # a format-1 build had no crop setting
    old = {k: v for k, v in BuildConfig().to_dict().items() if k not in ("crop", "face_lookahead")}
    former = BuildConfigFile.from_dict({"config": {**old, **stamp}, "command": None, "corpus": None, "root": None,
                                        "manifest": None, "python": None}, "build_config.json")
    assert LiveFaceTracker.from_build_config(former.config).config["crop"] == "head"


def built_stats(frames: list[np.ndarray]) -> FaceStats:
    stream = iter_face_crops(frames)
    list(stream)
    return stream.stats


def test_grid_face_hidden_is_masked(grid_dir):
    clip = grid_clips(grid_dir)[0]
    frames = [f.copy() for _, f in TimelineStream(clip)]
    hide = range(30, 50)  # 20 frames, longer than max_gap
    for index in hide:
        frames[index][:] = MISSING_VALUE  # the person leaves: an empty grey frame
    out = list(iter_face_crops(frames, lookahead=18))
    assert [f.index for f in out if not f.present] == list(hide)
    assert all((f.crop == MISSING_VALUE).all() for f in out if not f.present)
    assert all(f.crop.std() > 10 for f in out if f.present)
    causal = [f.index for f in iter_face_crops(frames) if not f.present]
    assert causal == list(range(causal[0], 50)) and 30 < causal[0] <= 41  # held <= max_gap


def test_grid_face_hidden_in_a_30fps_video(grid_dir, tmp_path):
    clip = grid_clips(grid_dir)[1]
    frames = [f.copy() for _, f in TimelineStream(clip)][:60]  # 60 frames, 2 s at 30 fps
    hidden_sources = range(20, 44)
    for index in hidden_sources:
        frames[index][:] = MISSING_VALUE
    times = [round(k * 1000 / 30) for k in range(60)]
    stream = crop_video_faces(write_gray_video(tmp_path / "v30.mkv", frames, times), lookahead=18)
    faces = list(stream)
    shown = expected_sources(times, 50)  # which source frame each 25 fps frame shows
    assert len(faces) == 50 and stream.timeline.stats.dropped == 10
    assert [f.present for f in faces] == [k not in hidden_sources for k in shown]


# --- mediapipe (only where it is installed: /work/venv-mp, not CI's main venv) --------


# medians measured by tools/calibrate_crops.py (docs/build.md "Crop geometry"):
# iod, eye row, mouth row, chin row (fractions of the crop side)
MEASURED = {
    ("talknet", "haar"): (0.528, -0.059, 0.562, 0.922),
    ("talknet", "mediapipe"): (0.526, -0.055, 0.569, 0.929),
    ("box", "haar"): (0.331, 0.394, 0.783, 1.008),
    ("head", "haar"): (0.220, 0.429, 0.689, 0.839),
}


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None, reason="needs mediapipe")
def test_preset_geometry_remeasured_with_the_face_mesh(grid_dir):
    tool = tool_module("calibrate_crops")  # it holds the face-mesh measurement
    mesh = tool.face_mesh()
    clips = grid_clips(grid_dir)
    landmarks = {c.name: tool.clip_landmarks(c, mesh) for c in clips}
    boxes = {(c.name, d): tool.tracked_boxes(c, d, {}) for c in clips for d in {d for _, d in MEASURED}}
    for (preset, detector), expected in MEASURED.items():
        rows = [r for c in clips for r in tool.preset_geometry(landmarks[c.name], boxes[c.name, detector],
                                                                detector, preset)]
        assert len(rows) >= 0.95 * sum(map(len, landmarks.values())), (preset, detector)
        median = np.median(np.array(rows), axis=0)[:4]
        assert median == pytest.approx(expected, abs=0.02), (preset, detector)
    target = (0.524, -0.060, 0.567, 0.929)  # TalkNet's formula on the S3FD-like box
    assert MEASURED["talknet", "haar"] == pytest.approx(target, abs=0.02)


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None, reason="needs mediapipe")
def test_mediapipe_detector_tracks_grid_faces(grid_dir):
    for clip in grid_clips(grid_dir):
        stream = crop_video_faces(clip, detector="mediapipe")
        faces = list(stream)
        assert stream.stats.coverage >= 0.95 and stream.config["detector"]["name"] == "mediapipe"
        assert all(f.crop.std() > 10 for f in faces if f.present)
