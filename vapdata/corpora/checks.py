"""What a found session lacks: blocking problems versus merely missing files."""

from __future__ import annotations

from vapdata.session import Session


def session_problems(session: Session) -> list[str]:
    """Why a session cannot be built (empty when it can): audio is the one hard need."""
    problems = []
    for speaker in session.speakers:
        if speaker.audio is None:
            detail = " (features only)" if speaker.features and speaker.video is None else ""
            problems.append(f"no audio for {speaker.role}{detail}")
    return problems


def missing_files(session: Session) -> list[str]:
    """Streams a session lacks, blocking or not (e.g. "novice video")."""
    missing = []
    for speaker in session.speakers:
        for stream in ("audio", "video"):
            if getattr(speaker, stream) is None:
                missing.append(f"{speaker.role} {stream}")
    return missing
