"""The Session record: what a corpus adapter knows about one dyadic recording.

Every adapter (NoXi layouts A/B/C, NoXi+J, manifests) returns these, and everything
downstream (VA, media, build, splits) reads only these, never a corpus folder. Speaker
order is fixed: ``speakers[0]`` is speaker A (channel 0; the expert in NoXi) and
``speakers[1]`` is speaker B (channel 1; the novice).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


def session_slug(session_id: str) -> str:
    """A session id with '/' replaced, safe as a file name and a WebDataset key (no dots):
    the name its shards and exported media carry."""
    return session_id.replace("/", "-").replace(".", "_")


@dataclass
class Speaker:
    """One participant's files. Any path may be None: missing files are normal."""

    role: str
    audio: Path | None = None
    video: Path | None = None
    # NOVA annotations by scheme name, e.g. {"voiceactivity": [Path(...annotation), ...]}
    annotations: dict[str, list[Path]] = field(default_factory=dict)
    transcript: Path | None = None  # MultiMediate `<role>.audio.transcript.annotation.csv`
    vad_txt: Path | None = None  # layout C `vad_<role>.txt`
    features: list[Path] = field(default_factory=list)  # SSI `*.stream~` feature files


@dataclass
class Session:
    """One dyadic session as found on disk, normalised across layouts."""

    id: str  # canonical, e.g. "noxi/001", "noxij/085", "edr/haru_03"
    corpus: str  # "noxi", "noxij", "edr", "dyadic"
    original_name: str  # folder name as found, e.g. "001_2016-03-17_Paris"
    folder: Path | None
    layout: str  # "A", "B", "C" or "manifest"
    speakers: tuple[Speaker, Speaker]
    language: str | None = None  # ISO 639-1 code ("en", "fr", "ja", ...), None if unknown
    site: str | None = None  # recording site (never used as the language)
    release_split: str | None = None  # e.g. layout B's "train" / "val" / "test-base"
    problems: list[str] = field(default_factory=list)  # why it cannot be built, if anything
    notes: list[str] = field(default_factory=list)  # remarks that do not block a build

    @property
    def number(self) -> int | None:
        """The corpus session number (NoXi 1-84, NoXi+J 85-150), None when it has none."""
        tail = self.id.rsplit("/", 1)[-1]
        return int(tail) if tail.isdigit() else None

    @property
    def slug(self) -> str:
        """The id with '/' replaced, safe as a file name and a WebDataset key (no dots)."""
        return session_slug(self.id)

    @property
    def has_media(self) -> bool:
        """True when both speakers have audio (video is optional for audio-only builds)."""
        return all(s.audio is not None for s in self.speakers)
