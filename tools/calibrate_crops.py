"""Calibrate and measure the face-crop presets on real faces (GRID) with mediapipe's face mesh.

Run it in an environment with mediapipe 0.10.21 (its wheel bundles the face mesh), GRID being
a folder of GRID corpus ``.mpg`` talking-face clips::

    python tools/calibrate_crops.py GRID
    python tools/calibrate_crops.py GRID --detectors haar,mediapipe,yunet \
        --detector-option yunet:model_path=face_detection_yunet_2023mar.onnx

1. On every frame, face-mesh landmarks (full frame) give the S3FD-like box: the bounding box
   of the face oval (WIDER FACE boxes, which S3FD learnt, hold the forehead, chin and
   cheeks). The median ratio of its longer side and centre to each detector's raw box are
   the calibration (``scale, dx, dy``) to store in ``vapdata.faces.crop.S3FD_CALIBRATION``.
2. Each preset is run through the build's face pipeline (tracking, smoothing, crop) and
   the landmarks are expressed in its crop: inter-ocular distance (iris centres) / side,
   eye, mouth and chin heights, mouth centre column and width, as fractions of the side.
   The ``target`` row is TalkNet's formula applied to the S3FD-like box itself.

``--reference OUT.json`` writes the S3FD-like box of every ``--reference-every``-th frame:
tests/data/grid_face_oval.json, which lets the tests check the Haar calibration without
mediapipe.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from vapdata.faces.crop import CROP_PRESETS, DEFAULT_CROP, preset_crop_box
from vapdata.faces.pipeline import crop_video_faces
from vapdata.media.video import TimelineStream

LEFT_IRIS, RIGHT_IRIS = 468, 473
UPPER_LIP, LOWER_LIP, MOUTH_LEFT, MOUTH_RIGHT, CHIN = 13, 14, 61, 291, 152


def face_mesh():
    """A static-image face mesh with iris landmarks (mediapipe imported here: optional)."""
    try:
        import mediapipe
    except ImportError:
        sys.exit("calibrate_crops needs mediapipe 0.10.21: pip install 'mmvap[mediapipe]' "
                 "(numpy < 2) and run it with that environment's python")

    return mediapipe.solutions.face_mesh.FaceMesh(
        static_image_mode=True, refine_landmarks=True, max_num_faces=1
    )


def oval_indices() -> list[int]:
    """Landmark indices of the face-mesh face oval."""
    import mediapipe

    return sorted({i for edge in mediapipe.solutions.face_mesh.FACEMESH_FACE_OVAL for i in edge})


def clip_landmarks(clip: Path, mesh) -> dict[int, np.ndarray]:
    """(478, 2) landmarks in frame pixels of every timeline frame where the mesh finds a face."""
    out = {}
    for index, rgb in TimelineStream(clip, gray=False):
        result = mesh.process(np.ascontiguousarray(rgb))
        if result.multi_face_landmarks:
            points = result.multi_face_landmarks[0].landmark
            height, width = rgb.shape[:2]
            out[index] = np.array([[p.x * width, p.y * height] for p in points])
    return out


def oval_box(points: np.ndarray, oval: list[int]) -> np.ndarray:
    """The S3FD-like box x0, y0, x1, y1: the bounding box of the face oval."""
    ring = points[oval]
    return np.concatenate([ring.min(axis=0), ring.max(axis=0)])


def tracked_boxes(clip: Path, detector: str, options: dict) -> dict[int, np.ndarray]:
    """The face box the build's pipeline gives each frame (tracked, smoothed, causal)."""
    stream = crop_video_faces(clip, detector=detector, detector_options=options or None)
    return {f.index: np.array(f.box) for f in stream if f.present}


def centre_side(box: np.ndarray) -> tuple[float, float, float]:
    """Centre x, centre y and longer side of a box."""
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, max(box[2] - box[0], box[3] - box[1])


def calibration(reference: list[np.ndarray], detected: list[np.ndarray]) -> dict[str, float]:
    """Median scale and centre offsets mapping detector boxes to S3FD-like boxes."""
    rows = []
    for ref, det in zip(reference, detected, strict=True):
        rx, ry, rside = centre_side(ref)
        dx, dy, dside = centre_side(det)
        rows.append([rside / dside, (rx - dx) / dside, (ry - dy) / dside])
    scale, dx, dy = np.median(np.array(rows), axis=0)
    return {"scale": round(float(scale), 3), "dx": round(float(dx), 3), "dy": round(float(dy), 3)}


def geometry(points: np.ndarray, crop_box) -> np.ndarray:
    """IOD, eye row, mouth row, chin row, mouth column, mouth width: fractions of the crop side."""
    x0, y0, x1, _ = crop_box
    side = x1 - x0
    local = (points - [x0, y0]) / side
    eyes = (local[LEFT_IRIS] + local[RIGHT_IRIS]) / 2
    mouth = (local[UPPER_LIP] + local[LOWER_LIP]) / 2
    return np.array([
        np.linalg.norm(local[LEFT_IRIS] - local[RIGHT_IRIS]),
        eyes[1],
        mouth[1],
        local[CHIN][1],
        (local[MOUTH_LEFT][0] + local[MOUTH_RIGHT][0]) / 2,
        np.linalg.norm(local[MOUTH_LEFT] - local[MOUTH_RIGHT]),
    ])


COLUMNS = ("iod", "eye_row", "mouth_row", "chin_row", "mouth_col", "mouth_width")


def preset_geometry(landmarks: dict, boxes: dict, detector: str, preset: str) -> list:
    """Geometry rows of a preset's crops of one clip, cut from its tracked ``boxes`` as the
    pipeline cuts them (frames with a face and landmarks)."""
    return [geometry(landmarks[i], preset_crop_box(box, preset, detector))
            for i, box in boxes.items() if i in landmarks]


def parse_options(values: list[str]) -> dict[str, dict]:
    """``detector:key=value`` flags -> {detector: {key: value}}."""
    out: dict[str, dict] = {}
    for value in values:
        name, _, pair = value.partition(":")
        key, _, setting = pair.partition("=")
        if not key or not setting:
            sys.exit(f"--detector-option {value!r}: expected DETECTOR:KEY=VALUE")
        out.setdefault(name, {})[key] = setting
    return out


def _one_line(match: re.Match) -> str:
    """A JSON list of numbers on one line."""
    return "[" + " ".join(match.group(1).split()) + "]"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="folder of GRID .mpg clips")
    parser.add_argument("--detectors", default="haar,mediapipe")
    parser.add_argument("--detector-option", action="append", default=[],
                        metavar="DETECTOR:KEY=VALUE")
    parser.add_argument("--reference", type=Path, default=None,
                        help="write S3FD-like boxes of sampled frames to this JSON")
    parser.add_argument("--reference-every", type=int, default=5)
    args = parser.parse_args(argv)
    clips = sorted(args.grid.glob("*.mpg"))
    if not clips:
        sys.exit(f"{args.grid}: no .mpg clips; pass the GRID fixtures folder")
    detectors = args.detectors.split(",")
    options = parse_options(args.detector_option)
    mesh, oval = face_mesh(), oval_indices()
    landmarks = {clip.name: clip_landmarks(clip, mesh) for clip in clips}
    report: dict = {"clips": [c.name for c in clips], "calibration": {}, "geometry": {}}
    print(f"{len(clips)} clips, {sum(map(len, landmarks.values()))} frames with landmarks")
    # the tracked box does not depend on the crop preset: track once, cut every preset from it
    tracked = {(c.name, name): tracked_boxes(c, name, options.get(name, {})) for c in clips for name in detectors}
    for name in detectors:
        pairs = [(oval_box(landmarks[c.name][i], oval), box) for c in clips
                 for i, box in tracked[c.name, name].items() if i in landmarks[c.name]]
        report["calibration"][name] = {**calibration(*zip(*pairs, strict=True)), "n": len(pairs)}
        print(f"calibration {name}: {report['calibration'][name]}")
    print(f"{'preset':8} {'detector':10} {'n':>4} " + " ".join(f"{c:>11}" for c in COLUMNS))
    target = [geometry(points, preset_crop_box(oval_box(points, oval), DEFAULT_CROP, "s3fd"))
              for marks in landmarks.values() for points in marks.values()]
    rows = {("target", "s3fd-like"): target}
    for preset in CROP_PRESETS:
        for name in detectors:
            rows[preset, name] = [row for c in clips for row in preset_geometry(
                landmarks[c.name], tracked[c.name, name], name, preset)]
    for (preset, name), values in rows.items():
        median = np.median(np.array(values), axis=0)
        report["geometry"][f"{preset}/{name}"] = {
            "n": len(values), **{c: round(float(v), 3) for c, v in zip(COLUMNS, median)}}
        print(f"{preset:8} {name:10} {len(values):4d} " + " ".join(f"{v:11.3f}" for v in median))
    if args.reference:
        boxes = {c.name: {str(i): [round(float(v), 1) for v in oval_box(p, oval)]
                          for i, p in landmarks[c.name].items() if i % args.reference_every == 0}
                 for c in clips}
        args.reference.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"source": "tools/calibrate_crops.py", "boxes": boxes, **report},
                          indent=1)
        args.reference.write_text(re.sub(r"\[\s+([^\[\]]*?)\s+\]", _one_line, text) + "\n")
        print(f"wrote {args.reference}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
