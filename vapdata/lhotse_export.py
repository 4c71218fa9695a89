"""Built shards as a lhotse corpus (`vapdata export lhotse --shards DIR --out M`).

For each indexed session, read every frame of its shards once (chunks overlap) and write::

    M/audio/<slug>.flac             both speakers' 16 kHz audio, channel 0 = A, 1 = B (the
                                    shards' 16-bit samples, losslessly)
    M/faces/<slug>.<role>.mp4       that speaker's 112x112 grey face crops at 25 fps (H.264, the
                                    build's face codec), mid-grey where no face was found
    M/faces/<slug>.<role>.mask.npy  (n_frames,) bool: the frames that hold a face
    M/recordings.jsonl.gz           a lhotse RecordingSet: one two-channel Recording per session
    M/supervisions.jsonl.gz         a lhotse SupervisionSet: one supervision per VA segment and
                                    speaker (channel, speaker, language; custom: corpus, role,
                                    session and ``faces`` = {path, mask, frame_rate, num_frames})

The speech time of the supervisions is the shards' VA (the index's ``va_segments``).
Media are written once: a session whose files and stamp (``M/media/<slug>.json``, the
index entry's fingerprints) are already there is not written again. lhotse imports torch,
so it is imported only when an export runs (vapdata itself stays torch-free).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vapdata.build.config import read_build_config
from vapdata.constants import (
    BUILD_CONFIG_NAME,
    FRAME_HZ,
    SAMPLE_RATE,
    SAMPLES_PER_FRAME,
    SPEAKER_KEYS,
)
from vapdata.errors import InputError
from vapdata.fsutil import atomic_output, atomic_write_bytes
from vapdata.index import IndexEntry, read_index
from vapdata.session import session_slug
from vapdata.shards import FaceCodec, iter_session_frames
from vapdata.shards.codecs import FaceVideoWriter, npy_bytes

RECORDINGS_FILE = "recordings.jsonl.gz"
SUPERVISIONS_FILE = "supervisions.jsonl.gz"


class LhotseExportError(InputError, ValueError):
    """Shards that cannot be exported (or an export lhotse rejects); the message says why."""


@dataclass
class SessionMedia:
    """Where one session's exported media live (absolute paths)."""

    audio: Path
    faces: list[Path]
    masks: list[Path]
    stamp: Path


@dataclass
class LhotseExport:
    """What an export wrote: the manifests, and per speaker key the speech seconds."""

    recordings: Path
    supervisions: Path
    n_recordings: int
    n_supervisions: int
    speech_s: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)  # sessions whose media were already there


def export_lhotse(shards_dir: Path, out_dir: Path, sessions: list[str] | None = None, progress: bool = True) -> LhotseExport:
    """Write the lhotse corpus of ``shards_dir`` (or of the listed ``sessions``) to ``out_dir``."""
    from lhotse import Recording, RecordingSet, SupervisionSet
    from lhotse.qa import validate_recordings_and_supervisions

    shards_dir, out_dir = Path(shards_dir), Path(out_dir).resolve()
    entries = selected_entries(shards_dir, sessions)
    codec = build_face_codec(shards_dir)
    recordings, supervisions, reused = [], [], []
    for entry in tqdm(entries, desc="sessions", unit="session", disable=not progress):
        media = session_media(out_dir, entry)
        if media_is_current(media, entry):
            reused.append(entry.id)
        else:
            write_session_media(shards_dir, entry, media, codec)
        recording = Recording.from_file(media.audio, recording_id=session_slug(entry.id))
        recordings.append(recording)
        supervisions += session_supervisions(entry, media, recording.duration)
    recording_set = RecordingSet.from_recordings(recordings)
    supervision_set = SupervisionSet.from_segments(supervisions)
    try:
        validate_recordings_and_supervisions(recording_set, supervision_set)
    except AssertionError as error:
        raise LhotseExportError(f"{shards_dir}: lhotse rejects the export ({error})") from None
    paths = [out_dir / RECORDINGS_FILE, out_dir / SUPERVISIONS_FILE]
    for manifest, path in zip((recording_set, supervision_set), paths):
        with atomic_output(path) as tmp:  # lhotse picks the format from the suffix
            gz = tmp.with_name(tmp.name + ".jsonl.gz")
            manifest.to_file(gz)
            gz.replace(tmp)
    speech = {key: sum(s.duration for s in supervisions if s.channel == c) for c, key in enumerate(SPEAKER_KEYS)}
    return LhotseExport(*paths, len(recordings), len(supervisions), speech, reused)


def selected_entries(shards_dir: Path, sessions: list[str] | None) -> list[IndexEntry]:
    """The index entries to export: all, or the listed session ids (unknown ids are an error)."""
    entries = read_index(shards_dir)  # a MissingIndexError (an InputError) names the missing index
    if not sessions:
        return entries
    known = {e.id: e for e in entries}
    unknown = [s for s in sessions if s not in known]
    if unknown:
        raise LhotseExportError(f"{shards_dir}/index.jsonl has no session {', '.join(unknown)}")
    return [known[s] for s in sessions]


def build_face_codec(shards_dir: Path) -> FaceCodec:
    """The face codec the shards were built with (build_config.json), else the default."""
    has_config = (Path(shards_dir) / BUILD_CONFIG_NAME).is_file()
    return read_build_config(shards_dir).config.codec if has_config else FaceCodec()


def roles_of(entry: IndexEntry) -> tuple[str, str]:
    """The speakers' roles (expert/novice in NoXi), else the speaker keys a, b."""
    roles = entry.roles or SPEAKER_KEYS
    return str(roles[0]), str(roles[1])


def session_media(out_dir: Path, entry: IndexEntry) -> SessionMedia:
    slug = session_slug(entry.id)
    faces = [out_dir / "faces" / f"{slug}.{role}.mp4" for role in roles_of(entry)]
    masks = [path.with_suffix(".mask.npy") for path in faces]
    return SessionMedia(out_dir / "audio" / f"{slug}.flac", faces, masks, out_dir / "media" / f"{slug}.json")


def _stamp(entry: IndexEntry) -> dict[str, Any]:
    return {"session": entry.id, "n_frames": entry.n_frames, "shards": [s.sha256 for s in entry.shards]}


def media_is_current(media: SessionMedia, entry: IndexEntry) -> bool:
    """Whether the session's media were written from these very shards (its stamp matches)."""
    files = [media.audio, *media.faces, *media.masks, media.stamp]
    if not all(path.is_file() for path in files):
        return False
    try:
        return json.loads(media.stamp.read_text()) == _stamp(entry)
    except json.JSONDecodeError:
        return False


def write_session_media(shards_dir: Path, entry: IndexEntry, media: SessionMedia, codec: FaceCodec) -> None:
    """Audio, face videos and masks of one session from its shards, every frame once; stamp last."""
    import soundfile as sf

    paths = [Path(shards_dir) / shard.name for shard in entry.shards]
    masks = []
    with (
        atomic_output(media.audio) as audio_tmp, atomic_output(media.faces[0]) as face_a,
        atomic_output(media.faces[1]) as face_b,
        sf.SoundFile(audio_tmp, "w", SAMPLE_RATE, 2, "PCM_16", format="FLAC") as audio,
        FaceVideoWriter(str(face_a), codec) as video_a, FaceVideoWriter(str(face_b), codec) as video_b,
    ):  # the writers close before the renames
        for chunk, new in iter_session_frames(paths, entry.n_frames, audio_dtype="int16"):
            audio.write(chunk.audio[:, new.start * SAMPLES_PER_FRAME :].T)
            video_a.write(chunk.faces[0, new])
            video_b.write(chunk.faces[1, new])
            masks.append(chunk.mask[new])
    masks = np.concatenate(masks)
    for speaker, path in enumerate(media.masks):
        atomic_write_bytes(path, npy_bytes(masks[:, speaker]))
    atomic_write_bytes(media.stamp, json.dumps(_stamp(entry)).encode())


def session_supervisions(entry: IndexEntry, media: SessionMedia, duration_s: float) -> list:
    """One supervision per VA segment and speaker (its channel), faces referenced in ``custom``."""
    from lhotse import SupervisionSegment

    slug, roles = session_slug(entry.id), roles_of(entry)
    out = []
    for channel, (key, role) in enumerate(zip(SPEAKER_KEYS, roles)):
        faces = {"path": str(media.faces[channel]), "mask": str(media.masks[channel]),
                 "frame_rate": FRAME_HZ, "num_frames": entry.n_frames}  # fmt: skip
        for number, (start, end) in enumerate(entry.va_segments.get(key, [])):
            if end > duration_s + 1e-6:
                raise LhotseExportError(f"{entry.id}: VA segment {start}-{end} s of {role} ends after the audio ({duration_s} s)")
            out.append(SupervisionSegment(
                id=f"{slug}-{role}-{number:05d}", recording_id=slug, start=float(start), duration=float(end - start),
                channel=channel, language=entry.language, speaker=f"{slug}-{role}",
                custom={"corpus": entry.corpus, "role": role, "session": entry.id, "faces": faces},
            ))  # fmt: skip
    return out
