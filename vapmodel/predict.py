"""Per-frame predictions of a trained run on a recording, a manifest session or a built session.

Every input becomes a stream of :class:`~vapmodel.frames.FrameInput` (40 ms of both
speakers' audio plus their face crops or camera frames) that runs through the streaming
path, each frame once, exactly as `vapmodel serve` runs a live stream:

- recordings (``--audio A.wav [B.wav] --video A.mp4 B.mp4``, or a manifest session):
  audio at any rate and width is resampled to 16 kHz as the build does
  (:class:`vapdata.media.audio.AudioReader`), video at any frame rate is read on the
  25 fps timeline (:class:`vapdata.media.video.TimelineStream`) and its faces are
  tracked live, causally, by the predictor; the session is trimmed to its shortest
  stream (:func:`vapdata.align.common_timeline`);
- a session of built shards (``--shards DIR --session ID``): its stored audio, crops
  and face masks, every frame once although chunks overlap.

The result is a :class:`PredictionTable` (columns :data:`COLUMNS`), written as Parquet
or CSV. ``time_s`` is the start of the frame; the outputs of a frame use input up to its
end (40 ms later).
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vapdata.align import common_timeline
from vapdata.constants import FRAME_HZ, SAMPLE_RATE, SAMPLES_PER_FRAME, SPEAKER_KEYS
from vapdata.errors import InputError
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import read_index
from vapdata.media.audio import AudioReader
from vapdata.media.video import TimelineStream, VideoError, probe_video
from vapdata.session import Session
from vapdata.shards import iter_session_frames
from vapmodel.frames import FrameInput, step_frame

COLUMNS = ("time_s", "frame", "p_now_a", "p_now_b", "p_future_a", "p_future_b", "va_a", "va_b", "face_a", "face_b")
TABLE_SUFFIXES = (".parquet", ".csv")


class PredictInputError(InputError, ValueError):
    """An input that cannot be predicted; the message names the file and the fix."""


@dataclass
class FrameSource:
    """One session's frames for the streaming path, with its length and alignment notes."""

    name: str
    n_frames: int
    frames: Iterable[FrameInput]
    warnings: list[str] = field(default_factory=list)
    cameras: bool = False  # raw camera frames: the predictor tracks the faces
    roles: tuple[str, str] = SPEAKER_KEYS  # the speakers' roles in the session (NoXi: expert, novice)
    media: list[Path] = field(default_factory=list)  # the recording's files (annotation tools link them)


# --- recordings -------------------------------------------------------------------------


def recording_source(audio: Sequence[Path], video: Sequence[Path | None] = (), name: str | None = None) -> FrameSource:
    """Frames of a recording: one stereo file (A left, B right) or one file per speaker."""
    audio = [Path(p) for p in audio]
    video = list(video) or [None, None]
    if len(audio) not in (1, 2) or len(video) != 2:
        raise PredictInputError("give --audio A.wav [B.wav] (one stereo file or one per speaker) and --video A.mp4 B.mp4")
    readers = _audio_readers(audio)
    durations = {  # a stereo file's duration counts once
        f"audio_{key}": reader.info.frames / reader.info.samplerate
        for key, reader in zip(SPEAKER_KEYS, readers[: len(audio)])
    }
    for key, path in zip(SPEAKER_KEYS, video):
        if path is not None:
            durations[f"video_{key}"] = _video_info(path).duration_s
    timeline = common_timeline(durations, FRAME_HZ)
    if timeline.n_frames == 0:
        lengths = ", ".join(f"{name} {seconds:.3f} s" for name, seconds in durations.items())
        raise PredictInputError(f"{audio[0]}: shorter than one 40 ms frame ({lengths})")
    frames = _recording_frames(readers, video, timeline.n_frames)
    cameras = any(path is not None for path in video)
    media = [*audio, *(path for path in video if path is not None)]
    return FrameSource(name or audio[0].stem, timeline.n_frames, frames, list(timeline.warnings), cameras, media=media)


def session_source(session: Session) -> FrameSource:
    """Frames of a manifest (or corpus) session from its speakers' audio and video files."""
    missing = [s.role for s in session.speakers if s.audio is None]
    if missing:
        raise PredictInputError(f"session {session.id}: no audio for {', '.join(missing)}; {'; '.join(session.notes)}")
    source = recording_source([s.audio for s in session.speakers], [s.video for s in session.speakers], session.id)
    source.roles = tuple(s.role for s in session.speakers)
    return source


def manifest_source(path: Path, session_id: str | None = None) -> FrameSource:
    """Frames of one session of a `dyadic` manifest (``session_id`` needed when it lists several)."""
    from vapdata.corpora.manifest import ManifestError, read_manifest

    try:
        sessions = read_manifest(path)
    except (ManifestError, OSError) as error:
        raise PredictInputError(str(error)) from None
    names = {s.id: s for s in sessions} | {s.original_name: s for s in sessions}
    if session_id is None and len(sessions) == 1:
        return session_source(sessions[0])
    if session_id in names:
        return session_source(names[session_id])
    listed = ", ".join(s.original_name for s in sessions) or "none"
    raise PredictInputError(f"{path}: pick one session with --session (sessions: {listed})")


def _audio_readers(paths: list[Path]) -> list[AudioReader]:
    """Two mono 16 kHz readers: the channels of one stereo file, or one (mixed-down) file each."""
    if len(paths) == 2:
        return [_reader(path) for path in paths]
    left = _reader(paths[0], 0)
    channels = left.info.channels
    if channels != 2:
        raise PredictInputError(
            f"{paths[0]} has {channels} channel(s): a single --audio file must be stereo "
            "(speaker A left, B right); otherwise pass one file per speaker: --audio A.wav B.wav"
        )
    return [left, _reader(paths[0], 1)]


def _reader(path: Path, channel: int | None = None) -> AudioReader:
    try:
        return AudioReader(path, SAMPLE_RATE, channel=channel)
    except (RuntimeError, OSError) as error:  # soundfile's LibsndfileError is a RuntimeError
        raise PredictInputError(f"{path}: cannot read it as audio ({error}); give a WAV/FLAC/OGG file") from None


def _video_info(path: Path) -> Any:
    try:
        return probe_video(path)
    except VideoError as error:
        raise PredictInputError(str(error)) from None


def _recording_frames(readers: list[AudioReader], video: list[Path | None], n_frames: int) -> Iterator[FrameInput]:
    audio = audio_frames([reader.blocks() for reader in readers], n_frames)
    if all(path is None for path in video):
        yield from (FrameInput(samples) for samples in audio)
        return
    cameras = [repeat(None) if path is None else camera_frames(path, n_frames) for path in video]
    for samples, frame_a, frame_b in zip(audio, *cameras):
        yield FrameInput(samples, frames=(frame_a, frame_b))


def audio_frames(blocks: Sequence[Iterator[np.ndarray]], n_frames: int) -> Iterator[np.ndarray]:
    """(2, 640) float32 frames from two streams of mono 16 kHz blocks (zero-padded at the end)."""
    pending = [np.zeros(0, np.float32), np.zeros(0, np.float32)]
    for _ in range(n_frames):
        for channel, stream in enumerate(blocks):
            while len(pending[channel]) < SAMPLES_PER_FRAME:
                block = next(stream, None)
                if block is None:
                    block = np.zeros(SAMPLES_PER_FRAME, np.float32)
                pending[channel] = np.concatenate([pending[channel], block])
        yield np.stack([samples[:SAMPLES_PER_FRAME] for samples in pending])
        pending = [samples[SAMPLES_PER_FRAME:] for samples in pending]


def camera_frames(path: Path, n_frames: int) -> Iterator[np.ndarray]:
    """Gray frames of a video on the 25 fps timeline, exactly ``n_frames`` of them.

    Gray straight from the decoder's luma plane, as the build reads video for its crops.
    """
    try:
        for _, gray in TimelineStream(path, fps=FRAME_HZ, n_frames=n_frames, gray=True):
            yield gray
    except VideoError as error:
        raise PredictInputError(str(error)) from None


# --- built shards -----------------------------------------------------------------------


def shard_source(shards_dir: Path, session_id: str) -> FrameSource:
    """Frames of one built session: its stored audio, face crops and masks."""
    try:
        entries = read_index(shards_dir)
    except FileNotFoundError as error:
        raise PredictInputError(str(error)) from None
    entry = next((e for e in entries if e.id == session_id), None)
    if entry is None:
        listed = ", ".join(e.id for e in entries[:10]) + (", ..." if len(entries) > 10 else "")
        raise PredictInputError(f"session {session_id!r} is not in {shards_dir}/index.jsonl (sessions: {listed})")
    paths = [Path(shards_dir) / shard.name for shard in entry.shards]
    roles = tuple(entry.roles or SPEAKER_KEYS)
    return FrameSource(entry.id, entry.n_frames, _shard_frames(paths, entry.n_frames), roles=roles)


def _shard_frames(paths: list[Path], n_frames: int) -> Iterator[FrameInput]:
    """Every frame once, in order, although consecutive chunks overlap."""
    for chunk, new in iter_session_frames(paths, n_frames):
        for i in range(new.start, chunk.n_frames):
            audio = chunk.audio[:, i * SAMPLES_PER_FRAME : (i + 1) * SAMPLES_PER_FRAME]
            yield FrameInput(audio, chunk.faces[:, i], chunk.mask[i])


# --- the per-frame table ----------------------------------------------------------------


@dataclass
class PredictionTable:
    """Per-frame outputs of one session: probabilities (N, 2) per speaker and face flags."""

    frame_hz: int
    p_now: np.ndarray
    p_future: np.ndarray
    va: np.ndarray
    face: np.ndarray  # (N, 2) bool

    def __len__(self) -> int:
        return len(self.p_now)

    def columns(self) -> dict[str, np.ndarray]:
        """The table's columns by name, in :data:`COLUMNS` order."""
        frame = np.arange(len(self), dtype=np.int64)
        out = {"time_s": frame / self.frame_hz, "frame": frame}
        for name in ("p_now", "p_future", "va", "face"):
            values = getattr(self, name)
            for index, key in enumerate(SPEAKER_KEYS):
                out[f"{name}_{key}"] = values[:, index]
        return {name: out[name] for name in COLUMNS}


class TableBuilder:
    """Collects one row per frame (from a predictor or a server's answers) into a table."""

    def __init__(self, frame_hz: int) -> None:
        self.frame_hz = frame_hz
        self.rows: dict[str, list[np.ndarray]] = {"p_now": [], "p_future": [], "va": [], "face": []}

    def add(self, p_now: Any, p_future: Any, va: Any, face: Any) -> None:
        for name, value in (("p_now", p_now), ("p_future", p_future), ("va", va)):
            self.rows[name].append(np.asarray(value, np.float32).reshape(2))
        self.rows["face"].append(np.asarray(face, bool).reshape(2))

    def table(self) -> PredictionTable:
        arrays = {name: np.stack(rows) if rows else np.zeros((0, 2)) for name, rows in self.rows.items()}
        arrays["face"] = arrays["face"].astype(bool)
        return PredictionTable(self.frame_hz, **arrays)


def predict_source(predictor: Any, source: FrameSource, progress: bool = True) -> PredictionTable:
    """Run every frame of ``source`` once through a fresh stream of ``predictor``."""
    predictor.reset()
    builder = TableBuilder(predictor.frame_hz)
    frames = tqdm(source.frames, total=source.n_frames, desc=source.name, unit="frame", disable=not progress)
    for frame in frames:
        out, face = step_frame(predictor, frame)
        builder.add(out.p_now, out.p_future, out.va, face)
    return builder.table()


def check_table_path(path: Path) -> Path:
    """``path`` if its suffix is a table format we write, else a PredictInputError."""
    if Path(path).suffix.lower() not in TABLE_SUFFIXES:
        raise PredictInputError(f"{path}: the output table must end in .parquet or .csv")
    return Path(path)


def write_table(table: PredictionTable, path: Path) -> None:
    """The table as Parquet (pyarrow) or CSV, chosen by the suffix; written atomically."""
    import pandas as pd

    frame = pd.DataFrame(table.columns())
    if check_table_path(path).suffix.lower() == ".csv":
        data = frame.to_csv(index=False).encode()
    else:
        buffer = io.BytesIO()
        frame.to_parquet(buffer, engine="pyarrow", index=False)
        data = buffer.getvalue()
    atomic_write_bytes(path, data)


def read_table(path: str | os.PathLike) -> PredictionTable:
    """A table written by :func:`write_table` (or the stream client)."""
    import pandas as pd

    path = check_table_path(Path(path))
    frame = pd.read_csv(path) if path.suffix.lower() == ".csv" else pd.read_parquet(path)
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise PredictInputError(f"{path}: not a prediction table (missing {', '.join(missing)})")
    pairs = {name: frame[[f"{name}_{k}" for k in SPEAKER_KEYS]].to_numpy() for name in ("p_now", "p_future", "va", "face")}
    times = frame["time_s"].to_numpy()
    frame_hz = int(round(1 / (times[1] - times[0]))) if len(times) > 1 else FRAME_HZ
    return PredictionTable(frame_hz, *(pairs[n].astype(np.float32) for n in ("p_now", "p_future", "va")),
                           pairs["face"].astype(bool))  # fmt: skip
