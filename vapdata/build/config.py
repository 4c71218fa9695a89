"""What a build is asked to do (:class:`BuildConfig`) and the fingerprints that let a rerun
skip sessions whose inputs and configuration did not change."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vapdata import __version__
from vapdata.constants import FRAME_HZ, SHARD_FORMAT_VERSION
from vapdata.faces.crop import DEFAULT_CROP, crop_preset
from vapdata.session import Session
from vapdata.shards import DEFAULT_SHARD_BYTES, ChunkLayout, FaceCodec


@dataclass(frozen=True)
class BuildConfig:
    """Everything that changes the bytes of the shards (fingerprinted for resumption)."""

    chunk_s: float = 60.0
    window_s: float = 12.0
    stride_s: float = 0.5
    shard_bytes: int = DEFAULT_SHARD_BYTES
    detector: str = "haar"
    detector_options: dict[str, Any] = field(default_factory=dict)
    crop: str = DEFAULT_CROP  # crop preset (vapdata.faces.crop.CROP_PRESETS)
    face_lookahead: int = 0  # frames of later video a frame's face may use (0: causal)
    face_crf: int = 20
    face_preset: str = "medium"
    va_source: str = "auto"
    va_scheme: str | None = None
    va_annotator: str | None = None
    av_shift: bool = False
    coverage_warning: float = 0.9

    def __post_init__(self) -> None:
        crop_preset(self.crop)  # ValueError naming the presets
        if self.face_lookahead < 0:
            raise ValueError(f"face_lookahead must be >= 0 frames, got {self.face_lookahead}")

    @property
    def layout(self) -> ChunkLayout:
        return ChunkLayout(self.chunk_s, self.window_s, self.stride_s, FRAME_HZ)

    @property
    def codec(self) -> FaceCodec:
        return FaceCodec(crf=self.face_crf, preset=self.face_preset)

    def to_json(self) -> dict:
        return {**asdict(self), "format_version": SHARD_FORMAT_VERSION, "tool_version": __version__}

    def fingerprint(self) -> str:
        """Hash of the configuration, format and tool version."""
        return _digest(self.to_json())


def _digest(value: object) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def input_fingerprint(session: Session) -> str:
    """Hash of the session record and of every input file's path, size and mtime.

    Paths are resolved first, so ``--root corpus`` and ``--root /abs/corpus`` agree.
    """
    files = []
    for speaker in session.speakers:
        paths = [speaker.audio, speaker.video, speaker.transcript, speaker.vad_txt]
        paths += [p for group in speaker.annotations.values() for p in group]
        for path in sorted({os.fspath(Path(p).resolve()) for p in paths if p is not None}):
            stat = Path(path).stat() if Path(path).exists() else None
            files.append([speaker.role, path, stat and stat.st_size, stat and stat.st_mtime_ns])
    record = {"id": session.id, "corpus": session.corpus, "language": session.language}
    return _digest({"session": record, "files": files})
