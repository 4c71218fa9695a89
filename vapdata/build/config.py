"""What a build is asked to do (:class:`BuildConfig`), the ``build_config.json`` that records
it (:class:`BuildConfigFile`) and the fingerprints that let a rerun skip sessions whose
inputs and configuration did not change."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from vapdata import __version__
from vapdata.constants import (
    BUILD_CONFIG_NAME,
    FRAME_HZ,
    READABLE_SHARD_FORMATS,
    SHARD_FORMAT_VERSION,
)
from vapdata.errors import ConfigError
from vapdata.faces.crop import CROP_PRESETS, DEFAULT_CROP
from vapdata.faces.detectors import DETECTORS
from vapdata.records import Record
from vapdata.session import Session
from vapdata.settings import check_settings, digest, setting
from vapdata.shards import DEFAULT_SHARD_BYTES, ChunkLayout, FaceCodec, LayoutError
from vapdata.shards.format1 import upgrade_build_config
from vapdata.va import SOURCES as VA_SOURCES

STAMP = ("format_version", "tool_version")  # written into build_config.json's "config" object

X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower",
                "veryslow", "placebo")  # fmt: skip


@dataclass(frozen=True)
class BuildConfig(Record):
    """Everything that changes the bytes of the shards (fingerprinted for resumption)."""

    chunk_s: float = setting(60.0, gt=0)
    window_s: float = setting(12.0, gt=0)
    stride_s: float = setting(0.5, gt=0)
    shard_bytes: int = setting(DEFAULT_SHARD_BYTES, ge=1)
    detector: str = "haar"  # a registered detector (vapdata.faces.detectors.DETECTORS)
    detector_options: dict[str, Any] = field(default_factory=dict)  # checked by the detector
    crop: str = setting(DEFAULT_CROP, choices=CROP_PRESETS)  # crop preset
    face_lookahead: int = setting(0, ge=0)  # frames of later video a frame's face may use (0: causal)
    face_crf: int = setting(20, ge=0, le=51)  # H.264 quality: 0 lossless, 51 worst
    face_preset: str = setting("medium", choices=X264_PRESETS)
    va_source: str = setting("auto", choices=("auto", *VA_SOURCES))
    va_scheme: str | None = None
    va_annotator: str | None = None
    av_shift: bool = False
    coverage_warning: float = setting(0.9, ge=0, le=1)  # warn below this share of frames with a face

    def __post_init__(self) -> None:
        """Every value in its range and a window that fits a chunk (ConfigErrors naming the
        key; ValueErrors too, for older callers). The detector is checked where it is
        chosen (:meth:`check_detector`): a plugin's name may be registered later."""
        check_settings(self)
        try:
            self.layout  # noqa: B018 - validates chunk/window/stride
        except LayoutError as error:
            raise ConfigError(f"chunk_s/window_s/stride_s: {error}", key="chunk_s/window_s/stride_s") from None

    def check_detector(self) -> None:
        """A ConfigError unless ``detector`` names a registered face detector."""
        if self.detector not in DETECTORS:
            raise ConfigError(f"detector must be one of {', '.join(DETECTORS)}, got {self.detector!r}",
                              key="detector")  # fmt: skip

    @property
    def layout(self) -> ChunkLayout:
        return ChunkLayout(self.chunk_s, self.window_s, self.stride_s, FRAME_HZ)

    @property
    def codec(self) -> FaceCodec:
        return FaceCodec(crf=self.face_crf, preset=self.face_preset)

    def fingerprint(self) -> str:
        """Hash of the configuration, format and tool version."""
        return digest(BuildConfigFile(self).to_dict()["config"])


@dataclass(frozen=True)
class BuildConfigFile(Record):
    """``build_config.json``: the last build's settings, the format and tool version that
    wrote them (stored inside ``config``, as the fingerprint covers them) and how the build
    was called. It describes the last build only: each session's layout is in its index entry."""

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = SHARD_FORMAT_VERSION
    READABLE: ClassVar[tuple[int, ...]] = READABLE_SHARD_FORMATS
    UPGRADE_HINT: ClassVar[str] = "rebuild the shards or upgrade vapdata"

    config: BuildConfig
    format_version: int = SHARD_FORMAT_VERSION
    tool_version: str = __version__
    command: str | None = None  # the command line
    corpus: str | None = None  # the corpus adapter, root folder and manifest the build read
    root: str | None = None
    manifest: str | None = None
    python: str | None = None  # Python version

    def to_dict(self) -> dict[str, Any]:
        record = super().to_dict()
        stamp = {k: record.pop(k) for k in STAMP}
        return {**record, "config": {**record["config"], **stamp}}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> BuildConfigFile:
        config = data.get("config") if isinstance(data, dict) else None
        if isinstance(config, dict):
            data = {**data, **{k: config[k] for k in STAMP if k in config},
                    "config": {k: v for k, v in config.items() if k not in STAMP}}
        return super().from_dict(data, where)

    @classmethod
    def upgrade(cls, data: dict[str, Any], version: int, where: str) -> dict[str, Any]:
        config = data.get("config")
        return {**data, "config": upgrade_build_config(config)} if isinstance(config, dict) else data


def read_build_config(shards_dir: str | os.PathLike) -> BuildConfigFile:
    """The ``build_config.json`` of a shard directory (RecordError naming it when missing or malformed)."""
    return BuildConfigFile.read(Path(shards_dir) / BUILD_CONFIG_NAME)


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
    return digest({"session": record, "files": files})
