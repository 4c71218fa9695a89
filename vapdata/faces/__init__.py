"""Face pipeline: pluggable detection, one causal face track per video, 112x112 gray crops."""

from vapdata.faces.crop import (
    CROP_PRESETS,
    DEFAULT_CROP,
    MISSING_VALUE,
    CropPreset,
    mouth_region,
    mouth_roi,
    preset_crop_box,
)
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
from vapdata.faces.live import LiveFaceTracker
from vapdata.faces.pipeline import (
    FaceCropStream,
    FaceFrame,
    FaceStats,
    FaceTracker,
    crop_video_faces,
    iter_face_crops,
)

__all__ = [
    "CROP_PRESETS",
    "DEFAULT_CROP",
    "DETECTORS",
    "MISSING_VALUE",
    "CropPreset",
    "DetectorError",
    "FaceCropStream",
    "FaceDetector",
    "FaceFrame",
    "FaceStats",
    "FaceTracker",
    "HaarDetector",
    "LiveFaceTracker",
    "MediaPipeDetector",
    "YuNetDetector",
    "crop_video_faces",
    "iter_face_crops",
    "make_detector",
    "mouth_region",
    "mouth_roi",
    "preset_crop_box",
    "register_detector",
]
