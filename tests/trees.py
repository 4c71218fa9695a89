"""Small corpus trees with the real NoXi / NoXi+J file naming, for tests.

Every tree is a few sessions with ~1 s of audio per speaker and known speech segments
written in the format of its layout, so tests can check discovery and that VA read back
equals what was written. Videos are three black 16x16 frames: scan probes them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import soundfile as sf

from vapdata.annotations.nova import Annotation, Label, annotation_filename, write_annotation
from vapdata.annotations.vadtxt import write_vad_txt
from vapdata.synth.face import write_video

AUDIO_S = 1.2
ROLES = ("expert", "novice")


def segments_for(number: int) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """Distinct, deterministic speech segments for session ``number`` (A, B)."""
    shift = (number % 7) * 0.01
    return (
        [(0.10 + shift, 0.40 + shift), (0.70, 0.90)],
        [(0.45 + shift, 0.65), (0.95, 1.10)],
    )


def write_wav(path: Path, rate: int = 48000, subtype: str = "PCM_24", seconds: float = AUDIO_S,
              segments: list[tuple[float, float]] | None = None) -> Path:  # fmt: skip
    """A mono tone burst during ``segments`` (quiet noise elsewhere)."""
    t = np.arange(int(rate * seconds)) / rate
    rng = np.random.default_rng(len(path.name))
    signal = 1e-3 * rng.standard_normal(t.size)
    for start, end in segments or []:
        on = (t >= start) & (t < end)
        signal[on] += 0.3 * np.sin(2 * np.pi * 180 * t[on]) * np.sin(2 * np.pi * 4 * t[on]) ** 2
    path.parent.mkdir(parents=True, exist_ok=True)
    sf.write(path, signal, rate, subtype=subtype)
    return path


def write_tiny_video(path: Path) -> Path:
    """A real, readable MP4 of three black 16x16 frames (~1 ms to write)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_video(path, iter([np.zeros((16, 16, 3), np.uint8)] * 3), 25, 16, 16)


def voiceactivity(segments, role: str, annotator: str = "gold") -> Annotation:
    rows = [Label(s, e, 0, 1.0) for s, e in segments]
    rows.append(Label(segments[-1][1] + 0.01, segments[-1][1] + 0.03, 1, 1.0))  # a breath
    return Annotation("voiceactivity", "DISCRETE", rows=rows, items={0: "VOICE", 1: "BREATH"},
                      role=role, annotator=annotator)  # fmt: skip


def layout_a_session(root: Path, folder: str, number: int, rate: int = 48000,
                     missing: tuple[str, ...] = (), binary: bool = False) -> Path:  # fmt: skip
    """``NNN_YYYY-MM-DD_City/`` with audio, video, SSI stream and NOVA voiceactivity."""
    session = root / folder
    for role, segments in zip(ROLES, segments_for(number)):
        if f"{role}.audio" not in missing:
            subtype = "PCM_24" if rate == 48000 else "PCM_16"
            write_wav(session / f"{role}.audio.wav", rate, subtype, segments=segments)
        if f"{role}.video" not in missing:
            write_tiny_video(session / f"{role}.video.mp4")
            write_tiny_video(session / f"{role}.video[crop].mp4")
        (session / f"{role}.face.stream").write_text("<stream/>")
        (session / f"{role}.face.stream~").write_bytes(b"\x00" * 8)
        if f"{role}.voiceactivity" not in missing:
            name = annotation_filename("voiceactivity", role, "gold")
            write_annotation(session / name, voiceactivity(segments, role), binary=binary)
    return session


def write_metadata(root: Path, languages: dict[int, str], kind: str = "xlsx") -> Path:
    """``NoXi_MetaData.xlsx`` (or a CSV version) with ``session_id`` and ``Language``."""
    frame = pd.DataFrame(
        {"session_id": list(languages), "Language": list(languages.values()), "Site": "x"}
    )
    root.mkdir(parents=True, exist_ok=True)
    if kind == "xlsx":
        path = root / "NoXi_MetaData.xlsx"
        with pd.ExcelWriter(path) as writer:
            pd.DataFrame({"note": ["sessions"]}).to_excel(writer, sheet_name="About", index=False)
            frame.to_excel(writer, sheet_name="Sessions", index=False)
    else:
        path = root / "NoXi_MetaData.csv"
        frame.to_csv(path, sep=";", index=False)
    return path


def layout_b_session(root: Path, corpus: str, split: str, number: int, language: str | None,
                     with_audio: bool = True) -> Path:  # fmt: skip
    """``<corpus>/<split>/NNN/`` with features, transcripts, language.annotation.csv."""
    session = root / corpus / split / f"{number:03d}"
    session.mkdir(parents=True, exist_ok=True)
    for role, segments in zip(ROLES, segments_for(number)):
        (session / f"{role}.audio.egemapsv2.stream~").write_bytes(b"\x00" * 16)
        (session / f"{role}.video.openface2.stream~").write_bytes(b"\x00" * 16)
        lines = [f"{s};{e};word{i};0.9" for i, (s, e) in enumerate(segments)]
        (session / f"{role}.audio.transcript.annotation.csv").write_text("\n".join(lines) + "\n")
        (session / f"{role}.engagement.annotation.csv").write_text("0;0.5;0.7;1\n")
        if with_audio:
            write_wav(session / f"{role}.audio.wav", 16000, "PCM_16", segments=segments)
    if language is not None:
        (session / "language.annotation.csv").write_text(f"0;600;{language};1\n")
    return session


def layout_c_session(root: Path, name: str, number: int, with_audio: bool = True) -> Path:
    """``Paris_01/`` with ``audio_<role>.wav`` and ``vad_<role>.txt``."""
    session = root / name
    for role, segments in zip(ROLES, segments_for(number)):
        write_vad_txt(session / f"vad_{role}.txt", segments, f"audio_{role}", duration_s=AUDIO_S)
        if with_audio:
            write_wav(session / f"audio_{role}.wav", 16000, "PCM_16", segments=segments)
    return session
