"""`vapdata build`: sessions -> aligned, chunked, sharded WebDataset archives.

Per session (:func:`build_session`): stream both speakers' audio (resampled blocks) and
face crops (one per 25 fps timeline frame) through rolling buffers that hold one chunk,
so memory is bounded by the chunk length, not the session length; estimate each
speaker's audio-video offset on the first chunk (optionally apply it to the video);
encode every chunk as one sample and write the session's shards under temporary names,
renamed only when the whole session succeeded.

Over a corpus (:func:`build_corpus`): ``-j`` worker processes, ``--part i/n`` slices for
cluster array jobs, a skip when a session's input and config fingerprints match its index
entry (``force`` rebuilds), a JSON build report with the reason of every failure, and
the index rewritten after every finished session so a killed build loses only the
sessions in flight.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from vapdata import __version__
from vapdata.align import (
    OffsetEstimate,
    Timeline,
    audio_energy,
    common_timeline,
    estimate_av_offset,
    mouth_activity,
)
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import (
    INDEX_NAME,
    IndexEntry,
    ShardInfo,
    partial_index_name,
    read_index_file,
    write_index_file,
)
from vapdata.session import Session
from vapdata.shards import (
    CROP_SIZE,
    DEFAULT_SHARD_BYTES,
    FORMAT_VERSION,
    FRAME_HZ,
    NO_FACE_GREY,
    PARTIAL_SUFFIX,
    SAMPLE_RATE,
    SPEAKER_KEYS,
    Chunk,
    ChunkLayout,
    ChunkSpan,
    FaceCodec,
    SessionShardWriter,
    encode_sample,
    sample_key,
)

REPORT_NAME = "build_report.json"
CONFIG_NAME = "build_config.json"


@dataclass(frozen=True)
class BuildConfig:
    """Everything that changes the bytes of the shards (fingerprinted for resumption)."""

    chunk_s: float = 60.0
    window_s: float = 12.0
    stride_s: float = 0.5
    shard_bytes: int = DEFAULT_SHARD_BYTES
    detector: str = "haar"
    detector_options: dict[str, Any] = field(default_factory=dict)
    face_crf: int = 20
    face_preset: str = "medium"
    va_source: str = "auto"
    va_scheme: str | None = None
    va_annotator: str | None = None
    av_shift: bool = False
    coverage_warning: float = 0.9

    @property
    def layout(self) -> ChunkLayout:
        return ChunkLayout(self.chunk_s, self.window_s, self.stride_s, FRAME_HZ)

    @property
    def codec(self) -> FaceCodec:
        return FaceCodec(crf=self.face_crf, preset=self.face_preset)

    def to_json(self) -> dict:
        return {**asdict(self), "format_version": FORMAT_VERSION, "tool_version": __version__}

    def fingerprint(self) -> str:
        """Hash of the configuration, format and tool version."""
        return _digest(self.to_json())


def _digest(value: object) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def input_fingerprint(session: Session) -> str:
    """Hash of the session record and of every input file's path, size and mtime."""
    files = []
    for speaker in session.speakers:
        paths = [speaker.audio, speaker.video, speaker.transcript, speaker.vad_txt]
        paths += [p for group in speaker.annotations.values() for p in group]
        for path in sorted({os.fspath(p) for p in paths if p is not None}):
            stat = Path(path).stat() if Path(path).exists() else None
            files.append([speaker.role, path, stat and stat.st_size, stat and stat.st_mtime_ns])
    record = {"id": session.id, "corpus": session.corpus, "language": session.language}
    return _digest({"session": record, "files": files})


# --- what a session build reads (injectable for tests) -------------------------------


class FaceSource(Protocol):
    """Iterable of face frames (``.crop``, ``.present``) with ``.stats`` afterwards."""

    def __iter__(self) -> Iterator[Any]: ...


class SessionMedia(Protocol):
    """The streams of one session; :class:`MediaSources` reads them from the files."""

    def durations(self) -> dict[str, float]: ...

    def va(self, duration_s: float) -> Any: ...

    def audio_blocks(self, speaker: int) -> tuple[Iterator[np.ndarray], Callable[[], dict]]: ...

    def faces(self, speaker: int, n_frames: int, shift_s: float) -> FaceSource | None: ...

    def detector_info(self) -> dict: ...


class MediaSources:
    """Reads a session's audio, video and VA through vapdata.media / faces / va."""

    def __init__(self, session: Session, config: BuildConfig) -> None:
        self.session = session
        self.config = config
        self._video_info: dict[int, Any] = {}

    def durations(self) -> dict[str, float]:
        from vapdata.media.audio import audio_info
        from vapdata.media.video import probe_video

        out = {}
        for index, (key, speaker) in enumerate(zip(SPEAKER_KEYS, self.session.speakers)):
            info = audio_info(speaker.audio)
            out[f"audio_{key}"] = info.frames / info.samplerate
            if speaker.video is not None:
                self._video_info[index] = probe_video(speaker.video)
                out[f"video_{key}"] = self._video_info[index].duration_s
        return out

    def va(self, duration_s: float):
        from vapdata.va import session_va

        return session_va(
            self.session,
            source=self.config.va_source,
            scheme=self.config.va_scheme,
            annotator=self.config.va_annotator,
            duration_s=duration_s,
        )

    def audio_blocks(self, speaker: int):
        from vapdata.media.audio import AudioReader

        reader = AudioReader(self.session.speakers[speaker].audio, SAMPLE_RATE)
        return reader.blocks(), lambda: reader.stats.to_json()

    def faces(self, speaker: int, n_frames: int, shift_s: float):
        from vapdata.faces.pipeline import iter_face_crops
        from vapdata.media.video import iter_timeline_frames

        path = self.session.speakers[speaker].video
        if path is None:
            return None
        start = self._video_info[speaker].start_s + shift_s if speaker in self._video_info else None
        timeline = iter_timeline_frames(path, fps=FRAME_HZ, n_frames=n_frames, start_s=start)
        stream = iter_face_crops(
            (frame for _, frame in timeline),
            self.config.detector,
            self.config.detector_options or None,
            CROP_SIZE,
        )
        stream.timeline = timeline
        return stream

    def detector_info(self) -> dict:
        from vapdata.faces.detectors import make_detector

        return make_detector(self.config.detector, self.config.detector_options or None).describe()


# --- rolling buffers ------------------------------------------------------------------


class RollingBuffer:
    """A window over a stream of array blocks (axis 0), pulled on demand, in one fixed array.

    ``take(start, end)`` returns items [start, end) of the stream (``end - start`` at most
    the capacity, ``len(storage)``); items before ``start`` are forgotten. The items live
    in ``storage``, allocated once by the caller and reused, so memory is the capacity
    plus the unused part of one block, whatever the stream length, and nothing is
    reallocated per request. The result is ``storage[:end - start]``, valid until the next
    ``take``. Past the end of the stream it is padded with ``fill``.
    """

    def __init__(self, blocks: Iterable[np.ndarray], storage: np.ndarray, fill: Any = 0) -> None:
        if len(storage) < 1:
            raise ValueError("the storage of a RollingBuffer must hold at least one item")
        self._blocks = iter(blocks)
        self._data = storage
        self._pending: np.ndarray | None = None  # the part of a block that did not fit yet
        self.capacity = len(storage)
        self.start = 0  # stream index of the first item held
        self.end = 0  # stream index after the last item held
        self.fill = fill
        self.exhausted = False

    def take(self, start: int, end: int) -> np.ndarray:
        if start < self.start:
            raise ValueError(f"items before {self.start} were already dropped (asked {start})")
        if end - start > self.capacity:
            raise ValueError(f"asked {end - start} items, the buffer holds {self.capacity}")
        self._drop_before(start)
        while self.end < end and self._pull():
            pass
        held = max(0, min(end, self.end) - start)
        out = self._data[: end - start]
        out[held:] = self.fill
        return out

    def drain(self) -> None:
        """Consume the rest of the stream without keeping it (so its statistics are final)."""
        self._pending = None
        for _ in self._blocks:
            pass
        self.exhausted = True

    def _drop_before(self, start: int) -> None:
        """Forget items before ``start``: move the kept ones to the front of the array."""
        keep = max(0, self.end - start)
        shift = start - self.start
        # pieces of at most ``shift`` items never overlap their destination
        for offset in range(0, keep if shift else 0, max(shift, 1)):
            size = min(shift, keep - offset)
            self._data[offset : offset + size] = self._data[shift + offset : shift + offset + size]
        if start > self.end:
            self._skip_to(start)
        self.start = start

    def _skip_to(self, start: int) -> None:
        """Pull and discard the stream up to item ``start`` (nothing is held)."""
        while self.end < start:
            block = self._next_block()
            if block is None:  # exhausted: everything from here on is padding
                self.end = start
                return
            used = min(len(block), start - self.end)
            self._pending = block[used:] if used < len(block) else None
            self.end += used

    def _pull(self) -> bool:
        """Append (part of) the next block; False once the stream is exhausted."""
        block = self._next_block()
        if block is None:
            return False
        position = self.end - self.start
        room = self.capacity - position
        self._data[position : position + min(room, len(block))] = block[:room]
        self._pending = block[room:] if len(block) > room else None
        self.end += min(room, len(block))
        return True

    def _next_block(self) -> np.ndarray | None:
        if self._pending is not None:
            block, self._pending = self._pending, None
            return block
        while not self.exhausted:
            block = next(self._blocks, None)
            if block is None:
                self.exhausted = True
            elif len(block):
                return np.asarray(block)
        return None


FACE_ROW = 1 + CROP_SIZE * CROP_SIZE  # one packed face frame: [present, crop pixels...]


class FaceBuffer:
    """Rolling crops and face-present flags of one speaker on the timeline.

    ``storage`` is a ``(capacity, FACE_ROW)`` uint8 array of rows [present, pixels...].
    """

    def __init__(
        self, source: FaceSource | None, storage: np.ndarray, absent_before: int = 0
    ) -> None:
        self.source = source
        self.absent_before = absent_before
        blocks = _face_rows(source) if source is not None else iter(())
        self._buffer = RollingBuffer(blocks, storage, fill=0)

    def take(self, start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
        """(crops (n, 112, 112) uint8, present (n,) bool) for frames [start, end).

        The crops are a view into the buffer, valid until the next ``take``.
        """
        packed = self._buffer.take(start, end)
        present = packed[:, 0].astype(bool)
        present[: max(0, self.absent_before - start)] = False
        crops = packed[:, 1:].reshape(-1, CROP_SIZE, CROP_SIZE)
        crops[~present] = NO_FACE_GREY
        return crops, present

    def stats(self) -> dict:
        if self.source is None:
            return {"video": False, "coverage": 0.0}
        out = {"video": True, **_as_dict(getattr(self.source, "stats", None))}
        timeline = getattr(self.source, "timeline", None)
        if timeline is not None:
            out["decode"] = _as_dict(timeline.stats)
        return out


def _as_dict(value: Any) -> dict:
    if value is None:
        return {}
    if hasattr(value, "to_dict"):
        return value.to_dict()
    return asdict(value) if hasattr(value, "__dataclass_fields__") else dict(value)


def _face_rows(source: FaceSource) -> Iterator[np.ndarray]:
    """Each face frame as a one-row uint8 block [present, crop pixels...]."""
    for face in source:
        row = np.empty((1, FACE_ROW), np.uint8)
        row[0, 0] = bool(face.present)
        row[0, 1:] = np.asarray(face.crop, np.uint8).reshape(-1)
        yield row


# --- one session ----------------------------------------------------------------------


class SessionBuildError(RuntimeError):
    """A session that could not be built; the message is the reason in the report."""


@dataclass
class SessionResult:
    """What building one session produced: its index entry and its report record."""

    entry: IndexEntry
    report: dict


def build_session(
    session: Session,
    out_dir: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    media: SessionMedia | None = None,
    progress: bool = True,
) -> SessionResult:
    """Build one session's shards in ``out_dir``; raises SessionBuildError on bad input."""
    media = media or MediaSources(session, config)
    started = time.perf_counter()
    durations = media.durations()
    timeline = common_timeline(durations)
    if timeline.n_frames == 0:
        raise SessionBuildError(f"no common span: stream durations {durations}")
    va = media.va(timeline.duration_s)
    storage = ChunkStorage(min(config.layout.chunk_frames, timeline.n_frames))
    audio = [_audio_buffer(media, s, storage.audio[s]) for s in (0, 1)]
    faces = [FaceBuffer(media.faces(s, timeline.n_frames, 0.0), storage.face_rows[s]) for s in (0, 1)]
    offsets = _probe_offsets(audio, faces, config.layout.chunk_frames, timeline.n_frames)
    shifts = [o.shift_frames if config.av_shift else 0 for o in offsets]
    if any(shifts):
        timeline, faces = _apply_shifts(media, durations, shifts, storage)
    writer = SessionShardWriter(out_dir, session.slug, config.shard_bytes)
    try:
        spans = config.layout.chunks(timeline.n_frames)
        static = _static_meta(session, config, va, offsets, shifts, media, timeline, len(spans))
        va_frames = _va_frames(va, timeline.n_frames)
        segments = va.to_json()
        bar = tqdm(spans, desc=session.id, unit="chunk", leave=False, disable=not progress)
        for span in bar:
            chunk = _read_chunk(session, span, audio, faces, storage, va_frames, segments, static)
            writer.write(encode_sample(chunk, config.codec))
        for buffer, _ in audio:
            buffer.drain()  # read to the end so the level statistics cover the whole file
        face_stats = [f.stats() for f in faces]
        audio_stats = [stats() for _, stats in audio]
        shards = writer.commit()
    except BaseException:
        writer.abort()
        raise
    warnings = timeline.warnings + _face_warnings(face_stats, config) + _audio_warnings(audio_stats)
    entry = IndexEntry(
        id=session.id,
        corpus=session.corpus,
        language=session.language,
        duration_s=timeline.duration_s,
        n_frames=timeline.n_frames,
        va_source=va.source,
        va_segments=va.to_json(),
        shards=[ShardInfo(s.name, s.sha256, s.bytes, s.samples) for s in shards],
        n_samples=sum(s.samples for s in shards),
        face_coverage=[float(f.get("coverage", 0.0)) for f in face_stats],
        input_fingerprint=input_fingerprint(session),
        config_fingerprint=config.fingerprint(),
        tool_version=__version__,
        extra={
            "roles": [s.role for s in session.speakers],
            "av_offsets_s": [round(o.offset_s, 4) for o in offsets],
            "av_shift_frames": shifts,
            "chunk_layout": config.layout.to_json(),
            "original_name": session.original_name,
        },
    )
    report = {
        "id": session.id,
        "status": "ok",
        "seconds": round(time.perf_counter() - started, 3),
        "warnings": warnings,
        "timeline": timeline.to_json(),
        "audio": audio_stats,
        "faces": face_stats,
        "av_offsets": [o.to_json() for o in offsets],
        "av_shift_frames": shifts,
        "va": {"source": va.source, "notes": list(getattr(va, "notes", []))},
        "samples": entry.n_samples,
        "bytes": sum(s.bytes for s in shards),
    }
    return SessionResult(entry, report)


def _audio_buffer(
    media: SessionMedia, speaker: int, storage: np.ndarray
) -> tuple[RollingBuffer, Callable[[], dict]]:
    blocks, stats = media.audio_blocks(speaker)
    return RollingBuffer(blocks, storage, fill=0.0), stats


def _probe_offsets(
    audio: Sequence[tuple[RollingBuffer, Callable]],
    faces: Sequence[FaceBuffer],
    probe_frames: int,
    n_frames: int,
) -> list[OffsetEstimate]:
    """Offsets estimated on the first chunk (the data the buffers hold anyway)."""
    end = min(probe_frames, n_frames)
    per_frame = SAMPLE_RATE // FRAME_HZ
    estimates = []
    for (samples, _), face in zip(audio, faces):
        crops, present = face.take(0, end)
        energy = audio_energy(samples.take(0, end * per_frame))
        estimates.append(estimate_av_offset(mouth_activity(crops, present), energy))
    return estimates


def _apply_shifts(
    media: SessionMedia, durations: dict[str, float], shifts: Sequence[int], storage: ChunkStorage
) -> tuple[Timeline, list[FaceBuffer]]:
    """Timeline and face streams with each video delayed by its shift (frames)."""
    shifted = dict(durations)
    for key, shift in zip(SPEAKER_KEYS, shifts):
        if f"video_{key}" in shifted:
            shifted[f"video_{key}"] -= max(shift, 0) / FRAME_HZ
    timeline = common_timeline(shifted)
    faces = [
        FaceBuffer(media.faces(s, timeline.n_frames, shifts[s] / FRAME_HZ), storage.face_rows[s],
                   absent_before=max(-shifts[s], 0))
        for s in (0, 1)
    ]
    return timeline, faces


def _va_frames(va: Any, n_frames: int) -> np.ndarray:
    """Session VA frames (n_frames, 2) uint8, padded or cut to the timeline."""
    frames = np.asarray(va.frames(FRAME_HZ, n_frames / FRAME_HZ), np.uint8)[:n_frames]
    if len(frames) < n_frames:
        frames = np.concatenate([frames, np.zeros((n_frames - len(frames), 2), np.uint8)])
    return frames


def _segments_in(segments: dict, start_s: float, end_s: float) -> dict:
    """Segments (session seconds) that overlap [start_s, end_s), per speaker."""
    return {k: [[s, e] for s, e in track if e > start_s and s < end_s] for k, track in segments.items()}


def _static_meta(session, config, va, offsets, shifts, media, timeline, n_chunks) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "session": session.id,
        "corpus": session.corpus,
        "language": session.language,
        "roles": [s.role for s in session.speakers],
        "frame_hz": FRAME_HZ,
        "sample_rate": SAMPLE_RATE,
        "session_n_frames": timeline.n_frames,
        "n_chunks": n_chunks,
        "layout": config.layout.to_json(),
        "va_source": va.source,
        "detector": media.detector_info(),
        "face_codec": config.codec.to_json(),
        "av_offsets_s": [round(o.offset_s, 4) for o in offsets],
        "av_shift_applied": [s / FRAME_HZ for s in shifts],
        "tool_version": __version__,
    }


class ChunkStorage:
    """Both speakers' rolling audio and face rows, one array per kind, allocated once.

    The rolling buffers fill ``audio[s]`` and ``face_rows[s]`` in place; as both speakers
    are always asked for the same span, the chunk's ``(2, ...)`` audio and faces are views
    of these arrays: building a chunk copies and allocates nothing large.
    """

    def __init__(self, capacity_frames: int) -> None:
        per_frame = SAMPLE_RATE // FRAME_HZ
        self.audio = np.empty((2, capacity_frames * per_frame), np.float32)
        self.face_rows = np.empty((2, capacity_frames, FACE_ROW), np.uint8)

    def faces(self, n_frames: int) -> np.ndarray:
        """(2, n_frames, 112, 112) view of the crops held."""
        return self.face_rows[:, :n_frames, 1:].reshape(2, n_frames, CROP_SIZE, CROP_SIZE)


def _read_chunk(session, span: ChunkSpan, audio, faces, storage: ChunkStorage, va_frames,
                segments, static) -> Chunk:
    first, last = span.sample_range(SAMPLE_RATE)
    for buffer, _ in audio:
        buffer.take(first, last)
    present = [face.take(span.start_frame, span.end_frame)[1] for face in faces]
    meta = {
        **static,
        "chunk_index": span.index,
        "start_frame": span.start_frame,
        "n_frames": span.n_frames,
        "start_s": span.start_s,
        "end_s": span.end_s,
    }
    return Chunk(
        key=sample_key(session.slug, span.index),
        audio=storage.audio[:, : last - first],
        faces=storage.faces(span.n_frames),
        mask=np.stack(present, axis=1),
        va=va_frames[span.start_frame : span.end_frame],
        va_segments=_segments_in(segments, span.start_s, span.end_s),
        meta=meta,
    )


def _face_warnings(face_stats: list[dict], config: BuildConfig) -> list[str]:
    out = []
    for key, stats in zip(SPEAKER_KEYS, face_stats):
        if not stats.get("video"):
            out.append(f"speaker {key}: no video, faces marked absent in every frame")
        elif stats.get("coverage", 0.0) < config.coverage_warning:
            out.append(
                f"speaker {key}: face found in only {stats['coverage']:.1%} of frames "
                f"(longest gap {stats.get('longest_gap_frames')} frames)"
            )
    return out


def _audio_warnings(audio_stats: list[dict]) -> list[str]:
    out = []
    for key, stats in zip(SPEAKER_KEYS, audio_stats):
        if stats.get("silent"):
            out.append(f"speaker {key}: audio is silent (RMS {stats.get('rms_dbfs')} dBFS)")
        if stats.get("clipped_fraction", 0) > 0.001:
            out.append(f"speaker {key}: {stats['clipped_fraction']:.2%} of audio samples clipped")
    return out


# --- a corpus -------------------------------------------------------------------------


@dataclass
class BuildPlan:
    """Which sessions a build will build, skip, or cannot build."""

    to_build: list[Session]
    skipped: list[dict]
    unusable: list[dict]


def select_part(sessions: Sequence[Session], part: int, n_parts: int) -> list[Session]:
    """Sessions of ``--part part/n_parts`` (1-based): every n-th session by sorted id."""
    if not 1 <= part <= n_parts:
        raise ValueError(f"part {part} is not in 1..{n_parts}")
    ordered = sorted(sessions, key=lambda s: s.id)
    return ordered[part - 1 :: n_parts]


def index_file_name(part: int = 1, n_parts: int = 1) -> str:
    """``index.jsonl`` for a whole build, a partial index for ``--part``."""
    return INDEX_NAME if n_parts == 1 else partial_index_name(part, n_parts)


def report_file_name(part: int = 1, n_parts: int = 1) -> str:
    return REPORT_NAME if n_parts == 1 else f"build_report.part-{part:03d}-of-{n_parts:03d}.json"


def existing_entries(out_dir: Path, index_name: str) -> dict[str, IndexEntry]:
    """Entries from ``index.jsonl`` and this build's own (partial) index, the latter winning."""
    entries: dict[str, IndexEntry] = {}
    for name in dict.fromkeys([INDEX_NAME, index_name]):
        path = out_dir / name
        if path.is_file():
            entries.update({e.id: e for e in read_index_file(path)})
    return entries


def is_up_to_date(entry: IndexEntry | None, session: Session, config: BuildConfig, out_dir: Path) -> bool:
    """True when the entry was built from the same inputs and config and its shards exist."""
    if entry is None:
        return False
    if entry.input_fingerprint != input_fingerprint(session):
        return False
    if entry.config_fingerprint != config.fingerprint():
        return False
    return all(
        (out_dir / s.name).is_file() and (out_dir / s.name).stat().st_size == s.bytes
        for s in entry.shards
    )


def plan_build(
    sessions: Sequence[Session],
    out_dir: Path,
    config: BuildConfig,
    entries: dict[str, IndexEntry],
    force: bool = False,
) -> BuildPlan:
    """Split sessions into to-build / up-to-date / unusable (with reasons)."""
    plan = BuildPlan([], [], [])
    for session in sessions:
        if session.problems or not session.has_media:
            reason = "; ".join(session.problems) or "audio missing for a speaker"
            plan.unusable.append({"id": session.id, "status": "unusable", "reason": reason})
        elif not force and is_up_to_date(entries.get(session.id), session, config, out_dir):
            plan.skipped.append({"id": session.id, "status": "skipped", "reason": "up to date"})
        else:
            plan.to_build.append(session)
    return plan


def remove_partials(out_dir: Path, sessions: Iterable[Session]) -> list[str]:
    """Delete leftover ``*.tar.partial`` files of these sessions (from a killed build)."""
    removed = []
    for session in sessions:
        for path in out_dir.glob(f"{session.slug}-*.tar{PARTIAL_SUFFIX}"):
            path.unlink()
            removed.append(path.name)
    return removed


SessionBuilder = Callable[[Session, Path, BuildConfig, bool], SessionResult]


def _default_builder(session: Session, out_dir: Path, config: BuildConfig, progress: bool) -> SessionResult:
    return build_session(session, out_dir, config, progress=progress)


def _run_one(builder: SessionBuilder, session: Session, out_dir: Path, config: BuildConfig,
             progress: bool) -> SessionResult | dict:
    """Build one session; failures come back as a report record (never raise)."""
    started = time.perf_counter()
    try:
        return builder(session, out_dir, config, progress)
    except Exception as error:  # noqa: BLE001 - a bad session must not stop the corpus
        return {
            "id": session.id,
            "status": "failed",
            "reason": f"{type(error).__name__}: {error}",
            "traceback": traceback.format_exc(limit=8),
            "seconds": round(time.perf_counter() - started, 3),
        }


@dataclass
class BuildOutcome:
    """The whole build: per-session records and where the index and report were written."""

    records: list[dict]
    index_path: Path
    report_path: Path

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.records if r["status"] == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failed

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.records)


def build_corpus(
    sessions: Sequence[Session],
    out_dir: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    jobs: int = 1,
    part: tuple[int, int] = (1, 1),
    force: bool = False,
    progress: bool = True,
    builder: SessionBuilder = _default_builder,
    provenance: dict | None = None,
) -> BuildOutcome:
    """Build (or bring up to date) every session of this part; see the module doc."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mine = select_part(sessions, *part)
    index_name = index_file_name(*part)
    entries = existing_entries(out_dir, index_name)
    remove_partials(out_dir, mine)
    plan = plan_build(mine, out_dir, config, entries, force)
    _write_json(out_dir / CONFIG_NAME, {"config": config.to_json(), **(provenance or {})})
    own_index = {e.id: e for e in read_index_file(out_dir / index_name)} if (out_dir / index_name).is_file() else {}
    records = plan.skipped + plan.unusable
    report_path = out_dir / report_file_name(*part)
    started = time.strftime("%Y-%m-%dT%H:%M:%S")

    def finish(result: SessionResult | dict) -> None:
        if isinstance(result, SessionResult):
            own_index[result.entry.id] = result.entry
            write_index_file(out_dir / index_name, list(own_index.values()))
            records.append(result.report)
        else:
            records.append(result)
        _write_report(report_path, records, config, started, part, provenance)

    _write_report(report_path, records, config, started, part, provenance)
    overall = tqdm(total=len(plan.to_build), desc="sessions", unit="session", disable=not progress)
    for result in _results(builder, plan.to_build, out_dir, config, jobs, progress):
        finish(result)
        overall.update(1)
    overall.close()
    if not (out_dir / index_name).is_file():
        write_index_file(out_dir / index_name, list(own_index.values()))
    return BuildOutcome(_sorted(records), out_dir / index_name, report_path)


def _results(builder, sessions, out_dir, config, jobs, progress) -> Iterator[SessionResult | dict]:
    """Results in completion order, in this process (jobs=1) or in ``jobs`` processes."""
    if jobs <= 1 or len(sessions) <= 1:
        for session in sessions:
            yield _run_one(builder, session, out_dir, config, progress)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending = {pool.submit(_run_one, builder, s, out_dir, config, progress) for s in sessions}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()


def _sorted(records: list[dict]) -> list[dict]:
    return sorted(records, key=lambda r: r["id"])


def _write_report(path: Path, records, config, started, part, provenance) -> None:
    counts = {s: sum(r["status"] == s for r in records) for s in ("ok", "skipped", "unusable", "failed")}
    _write_json(path, {
        "tool_version": __version__,
        "started": started,
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "part": list(part),
        "config_fingerprint": config.fingerprint(),
        "summary": counts,
        "sessions": _sorted(records),
        **(provenance or {}),
    })


def _write_json(path: Path, value: object) -> None:
    atomic_write_bytes(path, (json.dumps(value, indent=1, sort_keys=True, default=str) + "\n").encode())


__all__ = [
    "BuildConfig",
    "BuildOutcome",
    "MediaSources",
    "RollingBuffer",
    "SessionBuildError",
    "SessionResult",
    "build_corpus",
    "build_session",
    "input_fingerprint",
    "select_part",
]
