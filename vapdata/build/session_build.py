"""One session's build: streams -> aligned chunks -> encoded samples -> committed shards.

Both speakers' audio (resampled blocks) and face crops (one per 25 fps timeline frame)
flow through rolling buffers that hold one chunk, so memory is bounded by the chunk
length, not the session length. Each speaker's audio-video offset is estimated over the
whole session, from the mouth activity and audio energy of every chunk, on the frames
where VA says the speaker talks: while the chunks are written, or, when the offset is to be
applied to the video, in a first pass that reads the session without encoding it. Every
chunk is encoded as one sample;
the shards are written under temporary names and renamed only when the whole session
succeeded.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from vapdata import __version__
from vapdata.align import OffsetEstimate, OffsetTracks, common_timeline, unapplied_shift_warnings
from vapdata.build.buffers import ChunkStorage, FaceBuffer, RollingBuffer
from vapdata.build.config import BuildConfig, input_fingerprint
from vapdata.build.media import MediaSources, SessionMedia
from vapdata.constants import (
    FRAME_HZ,
    SAMPLE_RATE,
    SAMPLES_PER_FRAME,
    SHARD_FORMAT_VERSION,
    SPEAKER_KEYS,
)
from vapdata.errors import VapError
from vapdata.faces.crop import crop_description
from vapdata.index import IndexEntry, ShardInfo
from vapdata.session import Session
from vapdata.shards import (
    Chunk,
    ChunkSpan,
    SessionShardWriter,
    encode_sample,
    sample_key,
)
from vapdata.shards.meta import SampleMeta
from vapdata.shards.tario import WrittenShard


class SessionBuildError(VapError, RuntimeError):
    """A session that could not be built; the message is the reason in the report."""


@dataclass
class SessionResult:
    """What building one session produced: its index entry and its report record."""

    entry: IndexEntry
    report: dict


class SessionBuild:
    """The state of one session's build: its streams, timeline, VA, offsets and storage.

    Construction opens the streams and fixes the timeline (with ``av_shift``, after a first
    pass that estimates the A/V offsets); :meth:`write` encodes every chunk into shards
    (and estimates the offsets on the way, without ``av_shift``); :meth:`result` describes
    what was built.
    """

    def __init__(self, session: Session, config: BuildConfig, media: SessionMedia) -> None:
        self.session, self.config, self.media = session, config, media
        self.started = time.perf_counter()
        self.durations = media.durations()
        self.timeline = common_timeline(self.durations)
        if self.timeline.n_frames == 0:
            raise SessionBuildError(f"no common span: stream durations {self.durations}")
        self.va = media.va(self.timeline.duration_s)
        self.va_segments = self.va.to_json()
        self.storage = ChunkStorage(min(config.layout.chunk_frames, self.timeline.n_frames))
        self.offsets: list[OffsetEstimate] = []
        self.shifts = [0, 0]
        self._open_streams()
        if config.av_shift:
            self.offsets = self._scan_offsets()
            self.shifts = [o.shift_frames for o in self.offsets]
            self._apply_shifts()

    @property
    def offsets_json(self) -> list[dict]:
        return [o.to_json() for o in self.offsets]

    def _open_streams(self) -> None:
        """Both speakers' audio and face buffers from the start of the session (videos shifted)."""
        self.audio: list[RollingBuffer] = []
        self.audio_stats: list[Callable[[], dict]] = []
        for speaker in (0, 1):
            blocks, stats = self.media.audio_blocks(speaker)
            self.audio.append(RollingBuffer(blocks, self.storage.audio[speaker], fill=0.0))
            self.audio_stats.append(stats)
        self.faces = self._face_buffers(self.timeline.n_frames, self.shifts)

    def write(self, out_dir: str | os.PathLike, progress: bool) -> tuple[list[WrittenShard], list[dict], list[dict]]:
        """Encode every chunk into this session's shards; (shards, face stats, audio stats)."""
        writer = SessionShardWriter(out_dir, self.session.slug, self.config.shard_bytes)
        try:
            spans = self.config.layout.chunks(self.timeline.n_frames)
            static = self._static_meta(len(spans))
            va_frames = self._va_frames()
            tracks = None if self.offsets else OffsetTracks(self.timeline.n_frames, self.config.crop)
            tracked = 0  # frames [0, tracked) are in the tracks already (consecutive chunks overlap)
            bar = tqdm(spans, desc=self.session.id, unit="chunk", leave=False, disable=not progress)
            for span in bar:
                chunk = self._read_chunk(span, va_frames, static)
                if tracks is not None and span.end_frame > tracked:
                    new = max(tracked - span.start_frame, 0)
                    tracks.add(span.start_frame + new, chunk.faces[:, new:], chunk.mask[new:],
                               chunk.audio[:, new * SAMPLES_PER_FRAME :])
                    tracked = span.end_frame
                writer.write(encode_sample(chunk, self.config.codec))
            if tracks is not None:
                self.offsets = tracks.estimates(va_frames)
            for buffer in self.audio:
                buffer.drain()  # read to the end so the level statistics cover the whole file
            face_stats = [f.stats() for f in self.faces]
            audio_stats = [stats() for stats in self.audio_stats]
            return writer.commit(), face_stats, audio_stats
        except BaseException:
            writer.abort()
            raise

    def result(self, shards: list[WrittenShard], face_stats: list[dict], audio_stats: list[dict]) -> SessionResult:
        """The index entry and report record of the finished session."""
        session, timeline, va = self.session, self.timeline, self.va
        warnings = timeline.warnings + _face_warnings(face_stats, self.config) + _audio_warnings(audio_stats)
        warnings += list(va.warnings)  # annotation repairs (vapdata.va.clean_segments)
        if self.config.av_shift:
            warnings += unapplied_shift_warnings(self.offsets, SPEAKER_KEYS)
        entry = IndexEntry(
            id=session.id,
            corpus=session.corpus,
            language=session.language,
            duration_s=timeline.duration_s,
            n_frames=timeline.n_frames,
            va_source=va.source,
            va_segments=self.va_segments,
            shards=[ShardInfo(s.name, s.sha256, s.bytes, s.samples) for s in shards],
            n_samples=sum(s.samples for s in shards),
            face_coverage=[float(f.get("coverage", 0.0)) for f in face_stats],
            input_fingerprint=input_fingerprint(session),
            config_fingerprint=self.config.fingerprint(),
            tool_version=__version__,
            roles=[s.role for s in session.speakers],
            av_offsets=self.offsets_json,
            av_shift_frames=self.shifts,
            chunk_layout=self.config.layout,
            crop=self.config.crop,
            face_lookahead=self.config.face_lookahead,
            original_name=session.original_name,
        )
        report = {
            "id": session.id,
            "status": "ok",
            "seconds": round(time.perf_counter() - self.started, 3),
            "warnings": warnings,
            "timeline": timeline.to_json(),
            "audio": audio_stats,
            "faces": face_stats,
            "av_offsets": self.offsets_json,
            "av_shift_frames": self.shifts,
            "va": {"source": va.source, "notes": list(getattr(va, "notes", []))},
            "samples": entry.n_samples,
            "bytes": sum(s.bytes for s in shards),
        }
        return SessionResult(entry, report)

    def _face_buffers(self, n_frames: int, shifts: tuple[int, int] | list[int]) -> list[FaceBuffer]:
        """Both speakers' face streams on a timeline of ``n_frames``, each video delayed by its shift."""
        return [
            FaceBuffer(
                self.media.faces(s, n_frames, shifts[s] / FRAME_HZ),
                self.storage.face_rows[s],
                absent_before=max(-shifts[s], 0),
            )
            for s in (0, 1)
        ]

    def _scan_offsets(self) -> list[OffsetEstimate]:
        """A first pass over the whole session (read, not encoded): both speakers' offsets."""
        n_frames = self.timeline.n_frames
        tracks = OffsetTracks(n_frames, self.config.crop)
        for start in range(0, n_frames, self.storage.capacity_frames):
            end = min(start + self.storage.capacity_frames, n_frames)
            audio, present = self._take(start, end)
            tracks.add(start, self.storage.faces(end - start), present, audio)
        return tracks.estimates(self._va_frames())  # on the audio timeline, before any video shift

    def _apply_shifts(self) -> None:
        """Timeline and streams reopened, each video delayed by its shift (frames)."""
        shifted = dict(self.durations)
        for key, shift in zip(SPEAKER_KEYS, self.shifts):
            if f"video_{key}" in shifted:
                shifted[f"video_{key}"] -= max(shift, 0) / FRAME_HZ
        self.timeline = common_timeline(shifted)
        self._open_streams()

    def _va_frames(self) -> np.ndarray:
        """Session VA frames (n_frames, 2) uint8, padded or cut to the timeline."""
        n_frames = self.timeline.n_frames
        frames = np.asarray(self.va.frames(FRAME_HZ, n_frames / FRAME_HZ), np.uint8)[:n_frames]
        if len(frames) < n_frames:
            frames = np.concatenate([frames, np.zeros((n_frames - len(frames), 2), np.uint8)])
        return frames

    def _static_meta(self, n_chunks: int) -> dict:
        """The meta.json fields every chunk of the session shares."""
        session = self.session
        detector = self.media.detector_info()
        return {
            "format_version": SHARD_FORMAT_VERSION,
            "session": session.id,
            "corpus": session.corpus,
            "language": session.language,
            "roles": [s.role for s in session.speakers],
            "frame_hz": FRAME_HZ,
            "sample_rate": SAMPLE_RATE,
            "session_n_frames": self.timeline.n_frames,
            "n_chunks": n_chunks,
            "layout": self.config.layout,
            "va_source": self.va.source,
            "detector": detector,
            "crop": crop_description(self.config.crop, detector.get("name", "")),
            "face_lookahead": self.config.face_lookahead,
            "face_codec": self.config.codec.to_json(),
            "av_shift_applied": [s / FRAME_HZ for s in self.shifts],
            "tool_version": __version__,
        }

    def _read_chunk(self, span: ChunkSpan, va_frames: np.ndarray, static: dict) -> Chunk:
        """Chunk ``span`` as views of the storage (both speakers' buffers advanced to it)."""
        audio, present = self._take(span.start_frame, span.end_frame)
        meta = SampleMeta(
            **static,
            chunk_index=span.index,
            start_frame=span.start_frame,
            n_frames=span.n_frames,
            start_s=span.start_s,
            end_s=span.end_s,
        )
        return Chunk(
            key=sample_key(self.session.slug, span.index),
            audio=audio,
            faces=self.storage.faces(span.n_frames),
            mask=present,
            boxes=self.storage.boxes(span.n_frames),
            va=va_frames[span.start_frame : span.end_frame],
            va_segments=_segments_in(self.va_segments, span.start_s, span.end_s),
            meta=meta,
        )


    def _take(self, start_frame: int, end_frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Both speakers' buffers advanced to frames [start, end): audio (2, samples) as a view
        of the storage and face flags (n, 2); the crops are ``storage.faces(n)``."""
        for buffer in self.audio:
            buffer.take(start_frame * SAMPLES_PER_FRAME, end_frame * SAMPLES_PER_FRAME)
        present = [face.take(start_frame, end_frame)[1] for face in self.faces]
        return self.storage.audio[:, : (end_frame - start_frame) * SAMPLES_PER_FRAME], np.stack(present, axis=1)


def build_session(
    session: Session,
    out_dir: str | os.PathLike,
    config: BuildConfig | None = None,
    media: SessionMedia | None = None,
    progress: bool = True,
) -> SessionResult:
    """Build one session's shards in ``out_dir``; raises SessionBuildError on bad input."""
    config = config or BuildConfig()
    build = SessionBuild(session, config, media or MediaSources(session, config))
    return build.result(*build.write(out_dir, progress))


def _segments_in(segments: dict, start_s: float, end_s: float) -> dict:
    """Segments (session seconds) that overlap [start_s, end_s), per speaker."""
    return {k: [[s, e] for s, e in track if e > start_s and s < end_s] for k, track in segments.items()}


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
        out.extend(f"speaker {key}: {w}" for w in stats.get("warnings", []))  # e.g. a mixdown
    return out
