"""Synthetic dyadic turn-taking corpora in the real NoXi on-disk layouts.

``synthesize_corpus(out, sessions=4, minutes=2.0, layout="A", seed=0)`` writes a corpus
that the real adapters, annotation readers, VAD and face pipeline run on: per session a
generated conversation (:mod:`.conversation`), speech-like audio per speaker
(:mod:`.audio`), a face video per speaker (:mod:`.face`), ground-truth annotations and
metadata (:mod:`.layout`), and ``synth.json`` recording how it was made and the true
events and cues. Everything is a pure function of the seed. See docs/synthetic.md.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vapdata import __version__
from vapdata.errors import ConfigError
from vapdata.fsutil import atomic_write_bytes
from vapdata.synth.audio import Room, Voice, draw_voice, render_channels
from vapdata.synth.conversation import Conversation, TurnTakingStyle, generate_conversation
from vapdata.synth.face import FaceRenderer, Look, draw_look, face_tracks, write_video
from vapdata.synth.layout import (
    LAYOUTS,
    ROLES,
    SessionPlan,
    media_names,
    plan_sessions,
    session_capacity,
    write_annotations_a,
    write_annotations_b,
    write_metadata,
    write_vad_lists_c,
    write_wav,
)

MANIFEST_FILE = "synth.json"

__all__ = [
    "LAYOUTS",
    "MANIFEST_FILE",
    "Conversation",
    "SynthConfig",
    "SynthError",
    "SyntheticSession",
    "TurnTakingStyle",
    "check_request",
    "generate_conversation",
    "synthesize_corpus",
    "synthesize_session",
]


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic corpus apart from the seed and session count."""

    minutes: float = 2.0
    sample_rate: int = 48_000
    width: int = 320
    height: int = 240
    style: TurnTakingStyle = field(default_factory=TurnTakingStyle)
    room: Room = field(default_factory=Room)


@dataclass
class SyntheticSession:
    """One generated session in memory: the conversation, both audio channels, faces."""

    conversation: Conversation
    audio: np.ndarray  # (samples, 2) float32 at config.sample_rate
    voices: tuple[Voice, Voice]
    looks: tuple[Look, Look]
    face_seeds: tuple[np.random.SeedSequence, np.random.SeedSequence]


def synthesize_session(seed: int, index: int, config: SynthConfig) -> SyntheticSession:
    """Generate the conversation and audio of session ``index`` of corpus ``seed``."""
    conv_seq, voice_seq, audio_seq, face_a, face_b = np.random.SeedSequence([seed, index]).spawn(5)
    conversation = generate_conversation(
        config.minutes * 60.0, np.random.default_rng(conv_seq), config.style
    )
    rng = np.random.default_rng(voice_seq)
    voices = (draw_voice(rng, rng.random() < 0.5), draw_voice(rng, rng.random() < 0.5))
    looks = (draw_look(rng), draw_look(rng))
    audio = render_channels(
        conversation, voices, np.random.default_rng(audio_seq), config.sample_rate, config.room
    )
    return SyntheticSession(conversation, audio, voices, looks, (face_a, face_b))


def write_face_video(
    path: Path, session: SyntheticSession, speaker: int, fps: int, config: SynthConfig
) -> Path:
    """Render and encode one speaker's face video at ``fps``."""
    rng = np.random.default_rng(session.face_seeds[speaker])
    tracks = face_tracks(session.conversation, speaker, fps, rng)
    renderer = FaceRenderer(session.looks[speaker], config.width, config.height)
    return write_video(path, renderer.frames(tracks), fps, config.width, config.height)


def write_session(
    root: Path, plan: SessionPlan, session: SyntheticSession, layout: str, config: SynthConfig
) -> Path:
    """Write one session's media and annotations in ``layout``; return its folder."""
    folder = plan.folder(root, layout)
    folder.mkdir(parents=True, exist_ok=True)
    audio_name, video_name = media_names(layout)
    skip_media = plan.drop == "media"
    for speaker, role in enumerate(ROLES):
        if not skip_media:
            write_wav(
                folder / audio_name.format(role=role), session.audio[:, speaker], config.sample_rate
            )
        if video_name and not skip_media and plan.drop != video_name.format(role=role):
            write_face_video(
                folder / video_name.format(role=role), session, speaker, plan.fps, config
            )
    if layout == "A":
        write_annotations_a(folder, session.conversation)
    elif layout == "B":
        write_annotations_b(folder, session.conversation, plan.language)
    else:
        write_vad_lists_c(folder, session.conversation, plan)
    return folder


def _session_record(root: Path, folder: Path, plan: SessionPlan, session: SyntheticSession) -> dict:
    """What ``synth.json`` says about one session: names, rates, truth."""
    conv = session.conversation
    return {
        "folder": folder.relative_to(root).as_posix(),
        "session_id": plan.session_id,
        "site": plan.site,
        "language": plan.language,
        "fps": plan.fps,
        "missing": plan.drop,
        "voices": [asdict(v) for v in session.voices],
        "summary": conv.summary(),
        "transitions": [asdict(t) for t in conv.transitions],
        "cues": [asdict(c) for c in conv.cues],
    }


class SynthError(ConfigError):
    """A synthetic corpus that cannot be made as asked (the message says which value)."""


def check_request(sessions: int, minutes: float, layout: str) -> None:
    """Raise SynthError unless a corpus of this size and layout can be written."""
    if layout not in LAYOUTS:
        raise SynthError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if minutes <= 0:
        raise SynthError(f"minutes must be > 0, got {minutes}")
    if not 1 <= sessions <= session_capacity():
        raise SynthError(f"NoXi numbering has room for 1 to {session_capacity()} sessions, got {sessions}")


def synthesize_corpus(
    out: str | Path,
    sessions: int = 4,
    minutes: float = 2.0,
    layout: str = "A",
    seed: int = 0,
    *,
    drop_file: bool = True,
    config: SynthConfig | None = None,
    progress: bool = True,
) -> list[Path]:
    """Write a synthetic corpus of ``sessions`` sessions under ``out``; return their folders.

    ``config`` overrides sizes, rates and the turn-taking style (its ``minutes`` is
    replaced by ``minutes``). With ``drop_file`` the last session misses one file.
    """
    check_request(sessions, minutes, layout)
    config = replace(config or SynthConfig(), minutes=minutes)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    plans = plan_sessions(sessions, layout, drop_file=drop_file)
    folders, records = [], []
    for plan in tqdm(plans, desc="synth sessions", unit="session", disable=not progress):
        session = synthesize_session(seed, plan.index, config)
        folder = write_session(root, plan, session, layout, config)
        folders.append(folder)
        records.append(_session_record(root, folder, plan, session))
    if layout == "A":
        write_metadata(root, plans)
    manifest = {
        "generator": "vapdata.synth",
        "tool_version": __version__,
        "seed": seed,
        "layout": layout,
        "config": asdict(config),
        "sessions": records,
    }
    atomic_write_bytes(root / MANIFEST_FILE, json.dumps(manifest, indent=1).encode())
    return folders
