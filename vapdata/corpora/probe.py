"""Cheap readability checks of a session's files, so `scan` flags what `build` would fail on.

- Audio: soundfile reads the header (rate, channels, frames). Unreadable or empty audio
  is a problem; several channels are a note (the build mixes them down to mono).
- Video: PyAV opens the container and reads the stream info; unreadable video (a text
  file named ``.mp4``, 0 bytes) or a stream without frames is a problem.
- VA annotations: for every annotation source the session has (NOVA scheme, transcript,
  ``vad_*.txt``), the files a build would read are read in full and put through the
  segment hygiene against the audio duration. A damaged file or times outside the session
  are a problem; the repairs the hygiene would make are notes.
- Other NOVA annotations: the XML header only (a build never reads them); an unreadable
  one is a note.

Nothing here decodes media samples, so a scan stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from vapdata.annotations.nova import ANNOTATION_SUFFIX, read_annotation_header
from vapdata.annotations.validate import AnnotationFormatError
from vapdata.media.audio import audio_info
from vapdata.media.video import VideoError, probe_video
from vapdata.session import Session, Speaker
from vapdata.va import ANNOTATION_SOURCES, VASourceError, available_sources, session_va


@dataclass
class FileChecks:
    """What probing a session's files found: the shorter audio duration and any trouble."""

    duration_s: float | None = None
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def check_session_files(session: Session, scheme: str | None = None) -> FileChecks:
    """Probe the audio, video and annotations of ``session`` (headers; VA files in full)."""
    checks = FileChecks()
    durations = [_check_audio(s, checks) for s in session.speakers if s.audio is not None]
    if len(durations) == 2 and None not in durations:
        checks.duration_s = min(durations)
    for speaker in session.speakers:
        if speaker.video is not None:
            _check_video(speaker, checks)
        _check_annotation_headers(speaker, checks)
    if None not in durations:  # VA needs the duration; broken audio is reported already
        _check_va_sources(session, scheme, checks)
    return checks


def _check_audio(speaker: Speaker, checks: FileChecks) -> float | None:
    """The audio duration in seconds, or None (with a problem) when it cannot be used."""
    try:
        info = audio_info(speaker.audio)
    except (RuntimeError, OSError) as error:  # soundfile raises LibsndfileError (RuntimeError)
        checks.problems.append(f"{speaker.role} audio {speaker.audio} unreadable: {error}")
        return None
    if info.frames == 0 or info.samplerate <= 0:
        checks.problems.append(f"{speaker.role} audio {speaker.audio} has no samples")
        return None
    if info.channels > 1:
        checks.notes.append(
            f"{speaker.role} audio {speaker.audio.name}: {info.channels} channels, "
            "the build mixes them down to mono"
        )
    return info.frames / info.samplerate


def _check_video(speaker: Speaker, checks: FileChecks) -> None:
    try:
        info = probe_video(speaker.video)
    except VideoError as error:
        checks.problems.append(f"{speaker.role} video unreadable: {error}")
        return
    if info.n_frames <= 0 or info.duration_s <= 0:
        checks.problems.append(f"{speaker.role} video {speaker.video} has no frames")


def _check_annotation_headers(speaker: Speaker, checks: FileChecks) -> None:
    for path in _nova_headers(speaker):
        try:
            read_annotation_header(path)
        except (AnnotationFormatError, OSError) as error:
            checks.notes.append(f"annotation not readable (a build does not use it): {error}")


def _nova_headers(speaker: Speaker) -> list[Path]:
    paths = (p for files in speaker.annotations.values() for p in files)
    return sorted(p for p in paths if p.name.endswith(ANNOTATION_SUFFIX))


def _check_va_sources(session: Session, scheme: str | None, checks: FileChecks) -> None:
    """Read every annotation VA source the way a build does; failures are problems."""
    for source in available_sources(session, scheme):
        if source not in ANNOTATION_SOURCES:  # the audio VAD decodes samples: not in a scan
            continue
        try:
            va = session_va(session, source, scheme=scheme, duration_s=checks.duration_s)
        except (AnnotationFormatError, VASourceError, OSError) as error:
            checks.problems.append(f"VA source {source}: {error}")
            continue
        checks.notes.extend(f"VA source {source}: {w}" for w in va.warnings)
