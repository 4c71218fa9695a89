"""Voice activity per speaker: speech segments (seconds) from the best source a session has.

Sources, tried in this order by ``source="auto"`` (both speakers must have the source):

1. ``nova``: a NOVA scheme (``scheme=``, default ``voiceactivity``; any annotator unless
   ``annotator=``). DISCRETE: the ``VOICE`` item if the scheme has one, else every label
   but GARBAGE; FREE (e.g. ``transcription``): every non-empty label.
2. ``transcript``: the MultiMediate ``<role>.audio.transcript.annotation.csv``.
3. ``vadtxt``: the layout C ``vad_<role>.txt`` speech rows.
4. ``vad``: a voice-activity detector on each speaker's audio (``webrtc`` default,
   ``silero`` with the optional extra), with a cross-talk guard: where both channels
   look active and one is ``crosstalk_margin_db`` quieter than the other, the quieter one
   is taken as the partner's leakage into the microphone and dropped.

Every source goes through the same :class:`SegmentHygiene`, which also validates the
segments against the session duration and records every repair it makes
(:attr:`SessionVA.warnings`); the source used is recorded (e.g.
``nova:voiceactivity:gold``, ``vad:webrtc``). Frames come from the objective's
segment-to-frame rule (:func:`segments_to_va` below).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vapdata.annotations.csv import read_nova_csv, read_transcript
from vapdata.annotations.nova import (
    Annotation,
    SchemeType,
    parse_annotation_filename,
    read_annotation,
)
from vapdata.annotations.vadtxt import speech_segments
from vapdata.annotations.validate import AnnotationFormatError, check_span
from vapdata.errors import InputError
from vapdata.media.audio import audio_info, iter_audio_blocks
from vapdata.session import Session, Speaker

ANNOTATION_SOURCES = ("nova", "transcript", "vadtxt")  # read from files, no audio decoded
SOURCES = (*ANNOTATION_SOURCES, "vad")
DEFAULT_SCHEMES = ("voiceactivity", "va")  # tried when no scheme is named ("va": manifests)
SPEECH_ITEM = "VOICE"
VAD_BACKENDS = ("webrtc", "silero")
VAD_SAMPLE_RATE = 16000

Segments = list[tuple[float, float]]


class VASourceError(InputError, ValueError):
    """The requested VA source is not available for a session; the message says why."""


@dataclass(frozen=True)
class SegmentHygiene:
    """Clean-up applied to every speaker's segments, whatever their source.

    - ``min_gap_s`` (0.05): pauses shorter than this inside one speaker's speech are
      filled. 50 ms is below a 25 Hz frame and far below the 0.25 s minimum silence of
      a shift/hold event, so it removes detector flicker without creating or removing
      turn-taking events.
    - ``min_speech_s`` (0.05): speech stretches shorter than this (after merging) are
      dropped as clicks; every backchannel is longer.
    - ``clip`` (True): segments are clipped to [0, session duration].
    - ``range_slack_s`` (10) / ``range_slack_fraction`` (0.1): a segment lying wholly
      more than ``max(range_slack_s, range_slack_fraction x duration)`` outside
      [0, duration] fails the session (wrong file or time unit, not a small offset).

    Repairs are always noted (:func:`clean_segments`): zero-length rows dropped,
    segments clipped to the session, overlapping segments merged. Filling short gaps and
    dropping clicks are the documented hygiene and are not noted.
    """

    min_gap_s: float = 0.05
    min_speech_s: float = 0.05
    clip: bool = True
    range_slack_s: float = 10.0
    range_slack_fraction: float = 0.1

    def slack_s(self, duration_s: float) -> float:
        """How far outside [0, duration] a segment may start or end and still be clipped."""
        return max(self.range_slack_s, self.range_slack_fraction * duration_s)


@dataclass(frozen=True)
class VadSettings:
    """The audio VAD used when a session has no annotation-based VA.

    ``mode`` is webrtcvad's aggressiveness (0-3); ``frame_ms`` its frame (10/20/30);
    ``crosstalk_margin_db``: how much quieter than the partner's channel a frame must
    be to count as leakage (None turns the guard off); silero's ``threshold``.
    """

    backend: str = "webrtc"
    mode: int = 2
    frame_ms: int = 30
    crosstalk_margin_db: float | None = 10.0
    threshold: float = 0.5


def segments_to_va(
    segments_per_speaker: Sequence[Iterable[tuple[float, float]]],
    duration: float,
    frame_hz: float = 50,
) -> np.ndarray:
    """VA frames (N, n_speakers) uint8 from (start_s, end_s) speech segments, the reference rule.

    Both ends become ``int(t / (1 / hz))`` (float error included: 0.58 s → frame 28 at
    50 Hz) and frames [start, end) are set; N = ``int(duration / (1 / hz))`` (segment
    ends past N are clipped).
    """
    hop = 1 / frame_hz
    n_frames = int(duration / hop)
    va = np.zeros((n_frames, len(segments_per_speaker)), dtype=np.uint8)
    for channel, segments in enumerate(segments_per_speaker):
        for start, end in segments:
            va[int(start / hop) : int(end / hop), channel] = 1
    return va


@dataclass
class SessionVA:
    """Speech segments of speaker A and B, and where they came from.

    ``warnings``: what the readers and the hygiene repaired (the build reports them as
    the session's warnings); ``notes``: facts about the source (e.g. the cross-talk guard).
    """

    segments: tuple[Segments, Segments]
    source: str
    duration_s: float | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def frames(self, frame_hz: float, duration_s: float | None = None) -> np.ndarray:
        """(N, 2) uint8 VA frames at ``frame_hz`` by the objective's conversion."""
        duration = duration_s if duration_s is not None else self.duration_s
        if duration is None:
            duration = max((end for track in self.segments for _, end in track), default=0.0)
        return segments_to_va(self.segments, duration, frame_hz)

    def to_json(self) -> dict:
        """``{"a": [[s, e], ...], "b": [...]}`` as the shard format stores segments."""
        return {key: [[s, e] for s, e in track] for key, track in zip("ab", self.segments)}


# --- segment hygiene -------------------------------------------------------------------


def clean_segments(
    segments: Segments,
    hygiene: SegmentHygiene | None = None,
    duration_s: float | None = None,
    origin: str = "segments",
) -> tuple[Segments, list[str]]:
    """Validated, sorted, clipped, merged and filtered segments, plus a note per repair.

    ``origin`` (the file they were read from) starts every note and error. Raises
    AnnotationFormatError for a non-finite time, an end before its start, or a segment
    wholly outside the session by more than the hygiene's slack.
    """
    hygiene = hygiene or SegmentHygiene()
    spans = sorted(check_span(float(s), float(e), origin) for s, e in segments)
    if duration_s is not None:
        _check_range(spans, float(duration_s), hygiene, origin)
    repairs = _RepairCounts()
    if hygiene.clip:
        spans = _clipped(spans, duration_s, repairs)
    merged: Segments = []
    for start, end in spans:
        if end <= start:
            repairs.zero_length += 1
        elif merged and start - merged[-1][1] < hygiene.min_gap_s:
            repairs.overlaps += start < merged[-1][1]
            merged[-1] = (merged[-1][0], max(merged[-1][1], end))
        else:
            merged.append((start, end))
    kept = [(s, e) for s, e in merged if e - s >= hygiene.min_speech_s]
    return kept, repairs.notes(origin, duration_s)


@dataclass
class _RepairCounts:
    """How many segments the hygiene had to repair, by kind."""

    zero_length: int = 0
    clipped: int = 0
    overlaps: int = 0

    def notes(self, origin: str, duration_s: float | None) -> list[str]:
        bounds = f"[0, {duration_s:.3f}] s" if duration_s is not None else "t >= 0"
        texts = [
            (self.zero_length, "zero-length (or clipped-away) segments dropped"),
            (self.clipped, f"segments clipped to the session {bounds}"),
            (self.overlaps, "overlapping segments merged"),
        ]
        return [f"{origin}: {count} {text}" for count, text in texts if count]


def _clipped(spans: Segments, duration_s: float | None, repairs: _RepairCounts) -> Segments:
    upper = np.inf if duration_s is None else duration_s
    out = []
    for start, end in spans:
        clipped = (max(0.0, start), min(upper, end))
        repairs.clipped += clipped != (start, end) and clipped[1] > clipped[0]
        out.append(clipped)
    return out


def _check_range(spans: Segments, duration_s: float, hygiene: SegmentHygiene, origin: str) -> None:
    slack = hygiene.slack_s(duration_s)
    for start, end in spans:
        if end < -slack or start > duration_s + slack:
            raise AnnotationFormatError(
                f"{origin}: segment {start:g}..{end:g} s lies outside the session "
                f"(0..{duration_s:.3f} s, ±{slack:g} s allowed): wrong file or time unit?"
            )


# --- the sources -----------------------------------------------------------------------


def _nova_files(speaker: Speaker, scheme: str | None, annotator: str | None) -> list[Path]:
    schemes = (scheme,) if scheme else DEFAULT_SCHEMES
    for name in schemes:
        files = sorted(speaker.annotations.get(name, []))
        if annotator is not None:
            files = [f for f in files if parse_annotation_filename(f)[2] == annotator]
        if files:
            return files
    return []


def _read_any_annotation(path: Path, scheme: str) -> Annotation:
    if path.name.lower().endswith(".csv"):
        return read_nova_csv(path, scheme=scheme)
    return read_annotation(path)


def _same_annotator(files: list[list[Path]]) -> list[Path]:
    """Per speaker, the file of the first annotator (by name) both speakers have, if any."""
    names = [{parse_annotation_filename(p)[2]: p for p in reversed(f)} for f in files]
    common = sorted(set(names[0]) & set(names[1]), key=str)
    if common:
        return [n[common[0]] for n in names]
    return [f[0] for f in files]


def _annotation_speech(annotation: Annotation) -> Segments:
    if annotation.type is SchemeType.CONTINUOUS:
        raise VASourceError(
            f"scheme {annotation.scheme!r} is continuous; VA needs a DISCRETE or FREE scheme"
        )
    if annotation.type is SchemeType.DISCRETE and SPEECH_ITEM in annotation.items.values():
        return annotation.segments([SPEECH_ITEM])
    return annotation.segments()


@dataclass
class _RawVA:
    """What one source read, before hygiene: per speaker its segments and their file."""

    tracks: tuple[Segments, Segments]
    label: str
    origins: tuple[Path, Path]
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _nova_source(session: Session, scheme: str | None, annotator: str | None) -> _RawVA | None:
    files = [_nova_files(s, scheme, annotator) for s in session.speakers]
    if not all(files):
        return None
    chosen = _same_annotator(files)
    annotations = [
        _read_any_annotation(p, scheme or parse_annotation_filename(p)[0]) for p in chosen
    ]
    names = {parse_annotation_filename(p)[2] or "-" for p in chosen}
    label = f"nova:{annotations[0].scheme}:{'+'.join(sorted(names))}"
    tracks = tuple(_annotation_speech(a) for a in annotations)
    return _RawVA(
        tracks, label, tuple(chosen), warnings=[w for a in annotations for w in a.warnings]
    )


def _transcript_source(session: Session) -> _RawVA | None:
    if not all(s.transcript for s in session.speakers):
        return None
    files = tuple(s.transcript for s in session.speakers)
    return _RawVA(tuple(read_transcript(f).segments() for f in files), "transcript", files)


def _vadtxt_source(session: Session) -> _RawVA | None:
    if not all(s.vad_txt for s in session.speakers):
        return None
    files = tuple(s.vad_txt for s in session.speakers)
    return _RawVA(tuple(speech_segments(f) for f in files), "vadtxt", files)


def _vad_source(session: Session, settings: VadSettings) -> _RawVA | None:
    if not all(s.audio for s in session.speakers):
        return None
    files = tuple(s.audio for s in session.speakers)
    activity = [detect_speech(f, settings) for f in files]
    flags = [a.flags for a in activity]
    notes = []
    if settings.crosstalk_margin_db is not None:
        flags, dropped = crosstalk_guard(activity[0], activity[1], settings.crosstalk_margin_db)
        notes.append(f"cross-talk guard dropped {dropped[0]} A and {dropped[1]} B frames")
    hop = activity[0].hop_s
    segments = tuple(flags_to_segments(f, hop) for f in flags)
    return _RawVA(segments, f"vad:{settings.backend}", files, notes)


def available_sources(
    session: Session, scheme: str | None = None, annotator: str | None = None
) -> list[str]:
    """The VA sources both speakers of ``session`` have, in ``auto`` order (no file read)."""
    have = {
        "nova": all(_nova_files(s, scheme, annotator) for s in session.speakers),
        "transcript": all(s.transcript for s in session.speakers),
        "vadtxt": all(s.vad_txt for s in session.speakers),
        "vad": all(s.audio for s in session.speakers),
    }
    return [name for name in SOURCES if have[name]]


def session_va(
    session: Session,
    source: str = "auto",
    scheme: str | None = None,
    annotator: str | None = None,
    hygiene: SegmentHygiene | None = None,
    vad: VadSettings | None = None,
    duration_s: float | None = None,
) -> SessionVA:
    """Speech segments of both speakers from ``source`` ("auto" = first available).

    ``duration_s`` (default: the shorter speaker audio, if any) bounds the clipping and
    the range check. A damaged or implausible annotation raises AnnotationFormatError
    naming the file; every repair is listed in the result's ``warnings``.
    """
    if source != "auto" and source not in SOURCES:
        raise ValueError(
            f"unknown VA source {source!r}; choose auto or one of {', '.join(SOURCES)}"
        )
    duration = duration_s if duration_s is not None else session_duration(session)
    readers = {
        "nova": lambda: _nova_source(session, scheme, annotator),
        "transcript": lambda: _transcript_source(session),
        "vadtxt": lambda: _vadtxt_source(session),
        "vad": lambda: _vad_source(session, vad or VadSettings()),
    }
    for name in SOURCES if source == "auto" else (source,):
        found = readers[name]()
        if found is not None:
            return _cleaned(found, hygiene, duration)
    wanted = "any VA source" if source == "auto" else f"VA source {source!r}"
    raise VASourceError(
        f"{session.id}: {wanted} is not available for both speakers "
        f"(available: {', '.join(available_sources(session, scheme, annotator)) or 'none'})"
    )


def _cleaned(raw: _RawVA, hygiene: SegmentHygiene | None, duration: float | None) -> SessionVA:
    """The source's tracks through the hygiene, its repairs added to the warnings."""
    tracks, warnings = [], list(raw.warnings)
    for track, origin in zip(raw.tracks, raw.origins):
        segments, repairs = clean_segments(track, hygiene, duration, str(origin))
        tracks.append(segments)
        warnings.extend(repairs)
    return SessionVA(tuple(tracks), raw.label, duration, list(raw.notes), warnings)


def session_duration(session: Session) -> float | None:
    """The shorter of the two speakers' audio durations, None without audio."""
    durations = []
    for speaker in session.speakers:
        if speaker.audio is not None:
            info = audio_info(speaker.audio)
            durations.append(info.frames / info.samplerate)
    return min(durations) if len(durations) == 2 else None


# --- audio VAD ---------------------------------------------------------------------------


@dataclass
class FrameActivity:
    """A VAD's per-frame decisions and frame energies (dBFS) for one channel."""

    flags: np.ndarray  # bool (n_frames,)
    energy_db: np.ndarray  # float32 (n_frames,)
    hop_s: float


def detect_speech(path: str | os.PathLike, settings: VadSettings | None = None) -> FrameActivity:
    """Run the chosen VAD over a file, streaming; memory is bounded by the block size."""
    settings = settings or VadSettings()
    if settings.backend not in VAD_BACKENDS:
        raise ValueError(
            f"unknown VAD {settings.backend!r}; choose one of {', '.join(VAD_BACKENDS)}"
        )
    frame = VAD_SAMPLE_RATE * settings.frame_ms // 1000
    flags, energies = [], []
    classify = _webrtc_classifier(settings) if settings.backend == "webrtc" else None
    carry = np.zeros(0, dtype=np.float32)
    kept = []
    for block in iter_audio_blocks(path, VAD_SAMPLE_RATE):
        samples = np.concatenate([carry, block])
        usable = len(samples) // frame * frame
        frames = samples[:usable].reshape(-1, frame)
        carry = samples[usable:]
        energies.append(_frame_energy_db(frames))
        if classify is not None:
            flags.append(np.array([classify(f) for f in frames], dtype=bool))
        else:
            kept.append(samples[:usable])
    energy = np.concatenate(energies) if energies else np.zeros(0, np.float32)
    if classify is None:
        audio = np.concatenate(kept) if kept else np.zeros(0, np.float32)
        decided = _silero_flags(audio, frame, settings)
    else:
        decided = np.concatenate(flags) if flags else np.zeros(0, bool)
    return FrameActivity(decided, energy, settings.frame_ms / 1000)


def _frame_energy_db(frames: np.ndarray) -> np.ndarray:
    power = np.mean(np.square(frames, dtype=np.float64), axis=1)
    return (10 * np.log10(np.maximum(power, 1e-12))).astype(np.float32)


def _webrtc_classifier(settings: VadSettings):
    import webrtcvad

    vad = webrtcvad.Vad(settings.mode)

    def classify(frame: np.ndarray) -> bool:
        pcm = (np.clip(frame, -1.0, 1.0) * 32767).astype("<i2").tobytes()
        return vad.is_speech(pcm, VAD_SAMPLE_RATE)

    return classify


def _silero_flags(audio: np.ndarray, frame: int, settings: VadSettings) -> np.ndarray:
    try:
        import torch
        from silero_vad import get_speech_timestamps, load_silero_vad
    except ImportError:
        raise VASourceError(
            "the silero VAD needs the optional extra: pip install 'mmvap[silero]'"
        ) from None
    model = load_silero_vad()
    stamps = get_speech_timestamps(
        torch.from_numpy(audio), model, sampling_rate=VAD_SAMPLE_RATE, threshold=settings.threshold
    )
    flags = np.zeros(len(audio) // frame, dtype=bool)
    for stamp in stamps:
        flags[stamp["start"] // frame : -(-stamp["end"] // frame)] = True
    return flags


def crosstalk_guard(
    a: FrameActivity, b: FrameActivity, margin_db: float
) -> tuple[list[np.ndarray], tuple[int, int]]:
    """Drop frames where both channels are active and one is ``margin_db`` quieter.

    Returns the guarded flags of A and B and how many frames each lost.
    """
    n = min(len(a.flags), len(b.flags))
    fa, fb = a.flags[:n].copy(), b.flags[:n].copy()
    both = fa & fb
    diff = a.energy_db[:n] - b.energy_db[:n]
    leak_a, leak_b = both & (diff < -margin_db), both & (diff > margin_db)
    fa[leak_a], fb[leak_b] = False, False
    return [fa, fb], (int(leak_a.sum()), int(leak_b.sum()))


def flags_to_segments(flags: np.ndarray, hop_s: float) -> Segments:
    """Runs of True frames as (start_s, end_s) segments."""
    padded = np.concatenate([[False], np.asarray(flags, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(float(s * hop_s), float(e * hop_s)) for s, e in zip(edges[::2], edges[1::2])]
