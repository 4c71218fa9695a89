"""Square face crops by preset, resized to 112x112 gray, and the mouth region inside them.

A crop preset says which square of the frame the network sees, relative to a face box:

- ``talknet`` (default): TalkNet's demo framing. The demo crops the centre 112 of a 224
  resize of [y - bs, y + 1.8 bs] x [x - 1.4 bs, x + 1.4 bs] around an S3FD box (x, y its
  centre, bs half its longer side), so the network sees [y - 0.3 bs, y + 1.1 bs] x
  [x - 0.7 bs, x + 0.7 bs]: side 0.7 x the box's longer side, centre 0.2 x that side
  below the box centre, the face from the eyes to the chin. Our detectors' boxes are not
  S3FD boxes, so each detector's box is first mapped to the box S3FD would give
  (:data:`S3FD_CALIBRATION`).
- ``box``: the authors' release, the detector box itself without margin (a square of its
  longer side around its centre).
- ``head``: a whole-head view, the box with 25 % margin on each side.

Frames without a face get a constant mid-grey crop (never zeros), so a model input is
never a silent black frame; the face-present mask says which frames are real. Parts of a
crop outside the frame are filled with the same grey.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from vapdata.constants import CROP_SIZE, NO_FACE_GREY

MISSING_VALUE = NO_FACE_GREY  # mid-grey of a crop without a face (and of borders outside the frame)
MOUTH_SIZE = 88  # AV-HuBERT's mouth input: the 88x88 centre of a 96x96 mouth region
MOUTH_REGION_LIPS = 0.5  # AV-HuBERT's 96x96 region is twice as wide as the lips


@dataclass(frozen=True)
class BoxCalibration:
    """Maps a detector's box to the box S3FD gives on the same face.

    The S3FD-like box's longer side is ``scale`` x the detector box's longer side, its
    centre is the detector box's centre plus ``(dx, dy)`` x that side.
    """

    scale: float = 1.0
    dx: float = 0.0
    dy: float = 0.0


# Measured by tools/calibrate_crops.py on the four GRID clips (2026-12-15; see
# docs/build.md "Crop geometry"): the S3FD-like box is the bounding box of mediapipe's
# face-mesh face oval (WIDER FACE, S3FD's training set, boxes the forehead, chin and
# cheeks), medians over 300 frames, against the tracked and smoothed box the pipeline
# gives. YuNet (no model file here) learnt WIDER FACE boxes like S3FD: identity.
S3FD_CALIBRATION: dict[str, BoxCalibration] = {
    "haar": BoxCalibration(scale=0.895, dx=-0.005, dy=0.065),
    "mediapipe": BoxCalibration(scale=1.048, dx=0.001, dy=0.004),
    "yunet": BoxCalibration(),
}


@dataclass(frozen=True)
class CropPreset:
    """Crop square relative to a face box, and where the mouth lands in it.

    ``side``: crop side / the box's longer side; ``centre_y``: crop centre below the box
    centre, in box sides; ``calibrated``: map the box to the S3FD-like box first.
    ``mouth_row``, ``mouth_col`` (mouth centre) and ``mouth_width`` (corner to corner) are
    fractions of the crop side, measured on GRID with Haar boxes by
    tools/calibrate_crops.py (2026-12-15); they place :func:`mouth_region`.
    """

    name: str
    side: float
    centre_y: float
    calibrated: bool
    mouth_row: float
    mouth_col: float
    mouth_width: float


CROP_PRESETS: dict[str, CropPreset] = {
    "talknet": CropPreset("talknet", 0.7, 0.2, True, 0.562, 0.536, 0.400),
    "box": CropPreset("box", 1.0, 0.0, False, 0.783, 0.517, 0.251),
    "head": CropPreset("head", 1.5, 0.0, False, 0.689, 0.512, 0.167),
}
DEFAULT_CROP = "talknet"
FORMER_CROP = "head"  # the framing of shards built before crop presets (format 1)


def crop_preset(name: str | CropPreset) -> CropPreset:
    """The preset of that name (or the preset itself); ValueError naming the choices."""
    if isinstance(name, CropPreset):
        return name
    if name not in CROP_PRESETS:
        raise ValueError(f"unknown crop preset {name!r}; choose one of {', '.join(CROP_PRESETS)}")
    return CROP_PRESETS[name]


def s3fd_calibration(preset: CropPreset, detector: str) -> BoxCalibration | None:
    """The correction a calibrated preset applies to ``detector``'s boxes (none for
    uncalibrated presets; a detector without one is taken as S3FD-like as it is)."""
    return S3FD_CALIBRATION.get(detector, BoxCalibration()) if preset.calibrated else None


def crop_description(preset: str | CropPreset, detector: str) -> dict:
    """A preset's geometry and the calibration it applies to ``detector``'s boxes (for meta)."""
    preset = crop_preset(preset)
    calibration = s3fd_calibration(preset, detector)
    return {
        "preset": preset.name,
        "side": preset.side,
        "centre_y": preset.centre_y,
        "s3fd_calibration": None if calibration is None else asdict(calibration),
        "mouth_roi": list(mouth_roi(preset)),
    }


def preset_crop_box(
    box: np.ndarray, preset: str | CropPreset = DEFAULT_CROP, detector: str = "haar"
) -> tuple[float, float, float, float]:
    """The square ``x0, y0, x1, y1`` a preset cuts around a face ``box`` of ``detector``.

    A detector without a calibration (a custom one) is taken as S3FD-like as it is.
    """
    preset = crop_preset(preset)
    x0, y0, x1, y1 = (float(v) for v in box[:4])
    size = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    calibration = s3fd_calibration(preset, detector)
    if calibration is not None:
        cx, cy = cx + calibration.dx * size, cy + calibration.dy * size
        size *= calibration.scale
    half = preset.side * size / 2
    cy += preset.centre_y * size
    return cx - half, cy - half, cx + half, cy + half


def blank_crop(size: int = CROP_SIZE) -> np.ndarray:
    """The constant mid-grey crop used for frames without a face."""
    return np.full((size, size), MISSING_VALUE, np.uint8)


def crop_square(
    frame: np.ndarray, crop_box: tuple[float, float, float, float], size: int = CROP_SIZE
) -> np.ndarray:
    """Cut ``crop_box`` out of a gray frame (grey outside it) and resize to ``size``.

    A large crop is first area-averaged by a whole factor (OpenCV's fast path; the side
    is rounded to a multiple of it, around the same centre), then area-resized from
    less than twice ``size``: several times cheaper on 1080p video than one
    fractional area resize, with the same anti-aliasing.
    """
    x0, y0, x1, y1 = crop_box
    factor = max(1, round(x1 - x0) // size)
    side = max(1, round((x1 - x0) / factor)) * factor
    left, top = round((x0 + x1 - side) / 2), round((y0 + y1 - side) / 2)
    height, width = frame.shape[:2]
    inner = frame[max(top, 0) : min(top + side, height), max(left, 0) : min(left + side, width)]
    if inner.size == 0:
        return blank_crop(size)
    if inner.shape[:2] != (side, side):
        inner = cv2.copyMakeBorder(
            inner,
            max(0, -top),
            max(0, top + side - height),
            max(0, -left),
            max(0, left + side - width),
            cv2.BORDER_CONSTANT,
            value=MISSING_VALUE,
        )
    if factor > 1:
        inner = shrink_by(inner, factor)
    interpolation = cv2.INTER_AREA if inner.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(inner, (size, size), interpolation=interpolation)


def shrink_by(image: np.ndarray, factor: int) -> np.ndarray:
    """Area-average ``image`` by the whole ``factor`` (rows/columns past a multiple dropped)."""
    height, width = image.shape[0] // factor, image.shape[1] // factor
    whole = image[: height * factor, : width * factor]
    return cv2.resize(whole, (width, height), interpolation=cv2.INTER_AREA)


def mouth_roi(preset: str | CropPreset = DEFAULT_CROP) -> tuple[float, float, float]:
    """AV-HuBERT's 96x96 mouth region in a preset's crops: (centre row, centre col, side).

    Fractions of the crop side. The rule: a square centred on the preset's measured mouth
    centre, twice as wide as the lips (as in AV-HuBERT's regions, cut around the mouth
    landmarks of faces aligned to a mean face), shifted inside the crop when it would
    stick out. The same convention as ``vapmodel.backbones.avhubert.mouth_rois(roi=...)``.
    """
    preset = crop_preset(preset)
    side = min(1.0, preset.mouth_width / MOUTH_REGION_LIPS)
    row = min(max(preset.mouth_row, side / 2), 1 - side / 2)
    col = min(max(preset.mouth_col, side / 2), 1 - side / 2)
    return row, col, side


def mouth_square(roi: tuple[float, float, float], height: int, width: int) -> tuple[int, int, int]:
    """Top, left and side in pixels of the centre 88/96 of a mouth region ``roi`` (centre
    row, centre column, side as fractions of the crop): AV-HuBERT is tested on the 88x88
    centre of its 96x96 regions. Not clipped to the crop: callers decide what sticking out means."""
    row, col, side = roi
    pixels = round(side * min(height, width) * MOUTH_SIZE / 96)
    return round(row * height - pixels / 2), round(col * width - pixels / 2), pixels


def mouth_region(crops: np.ndarray, preset: str | CropPreset = DEFAULT_CROP) -> np.ndarray:
    """Whisper-Flamingo's mouth input from face crops: (..., S, S) uint8 -> (..., 88, 88) uint8.

    The centre 88/96 of :func:`mouth_roi`'s region (AV-HuBERT is tested on the 88x88
    centre of its 96x96 regions), resized to 88x88 (area when shrinking, else linear).
    """
    crops = np.asarray(crops, np.uint8)
    size = crops.shape[-1]
    top, left, pixels = mouth_square(mouth_roi(preset), size, size)
    pixels = max(1, pixels)
    top, left = min(max(top, 0), size - pixels), min(max(left, 0), size - pixels)
    flat = crops[..., top : top + pixels, left : left + pixels].reshape(-1, pixels, pixels)
    interpolation = cv2.INTER_AREA if pixels > MOUTH_SIZE else cv2.INTER_LINEAR
    out = [cv2.resize(c, (MOUTH_SIZE, MOUTH_SIZE), interpolation=interpolation) for c in flat]
    return np.stack(out).reshape(*crops.shape[:-2], MOUTH_SIZE, MOUTH_SIZE)
