"""The format's constants, defined once and imported everywhere (numpy-free, torch-free).

Shards, loaders, models and the streaming path all run on one timeline: 25 video frames
per second, 16 kHz audio, so 640 audio samples per frame. Faces are 112x112 grayscale
crops; a frame without a face holds mid-grey. File names of a shard directory live here
too, so that a reader and a writer can never disagree.
"""

from __future__ import annotations

FRAME_HZ = 25  # video frames (and model frames) per second
SAMPLE_RATE = 16_000  # audio samples per second
SAMPLES_PER_FRAME = SAMPLE_RATE // FRAME_HZ  # 640
CROP_SIZE = 112  # face crop side in pixels
NO_FACE_GREY = 128  # pixel value of a crop without a face (and of borders outside the frame)

SHARD_FORMAT_VERSION = 2  # the shard format written (2: + boxes.npy, crop preset, face look-ahead)
READABLE_SHARD_FORMATS = (1, 2)  # the shard formats read (samples and index entries alike)

INDEX_NAME = "index.jsonl"
SPLITS_NAME = "splits.json"
BUILD_CONFIG_NAME = "build_config.json"
BUILD_REPORT_NAME = "build_report.json"

SPEAKER_KEYS = ("a", "b")  # speaker A (channel 0, NoXi expert), speaker B (channel 1, novice)
