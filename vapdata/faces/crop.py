"""Square face crops: a box with margin around the (smoothed) face, resized to 112x112 gray.

Frames without a face get a constant mid-grey crop (never zeros), so a model input is
never a silent black frame; the face-present mask says which frames are real. Parts of a
crop outside the frame are filled with the same grey.
"""

from __future__ import annotations

import cv2
import numpy as np

MISSING_VALUE = 128  # mid-grey of a crop without a face (and of borders outside the frame)


def square_crop_box(
    box: np.ndarray, margin: float = 0.25, offset_y: float = 0.0
) -> tuple[float, float, float, float]:
    """Square ``x0, y0, x1, y1`` around ``box`` (x0, y0, x1, y1).

    Side = longest box side x (1 + 2 x margin); centre = box centre shifted down by
    ``offset_y`` x that side of the box (TalkNet's demo crop, which targets the lower
    face, is roughly ``margin=-0.15, offset_y=0.2`` of an S3FD box).
    """
    x0, y0, x1, y1 = (float(v) for v in box[:4])
    size = max(x1 - x0, y1 - y0)
    half = size * (1 + 2 * margin) / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2 + offset_y * size
    return cx - half, cy - half, cx + half, cy + half


def blank_crop(size: int = 112) -> np.ndarray:
    """The constant mid-grey crop used for frames without a face."""
    return np.full((size, size), MISSING_VALUE, np.uint8)


def crop_square(
    frame: np.ndarray, crop_box: tuple[float, float, float, float], size: int = 112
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
