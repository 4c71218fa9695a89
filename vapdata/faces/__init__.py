"""Face pipeline: pluggable detection, one tracked face per video, 112x112 gray crops."""

from vapdata.faces.crop import MISSING_VALUE
from vapdata.faces.detectors import (
    DETECTORS,
    DetectorError,
    FaceDetector,
    HaarDetector,
    MediaPipeDetector,
    YuNetDetector,
    make_detector,
    register_detector,
)
from vapdata.faces.pipeline import (
    FaceCropStream,
    FaceFrame,
    FaceStats,
    crop_video_faces,
    iter_face_crops,
)

__all__ = [
    "DETECTORS",
    "MISSING_VALUE",
    "DetectorError",
    "FaceCropStream",
    "FaceDetector",
    "FaceFrame",
    "FaceStats",
    "HaarDetector",
    "MediaPipeDetector",
    "YuNetDetector",
    "crop_video_faces",
    "iter_face_crops",
    "make_detector",
    "register_detector",
]
