"""One timeline per session: common span, duration mismatches, audio-video offsets.

Every stream (both speakers' audio and video) starts at t = 0 and the session is cut to
the shortest one, in whole video frames, so audio samples = 640 x frames by construction.
The audio-video offset of each speaker is estimated by cross-correlating how open the
mouth looks in the face crops with the audio energy of the same speaker, and says whether
it can be trusted (:class:`OffsetEstimate`); it is reported, and applied to the video only
when asked and reliable (:func:`shift_frames`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vapdata.constants import FRAME_HZ, SAMPLE_RATE
from vapdata.faces.crop import DEFAULT_CROP, CropPreset, crop_preset
from vapdata.shards.layout import samples_per_frame

MISMATCH_WARN_S = 1.0
# The offset rule, calibrated on real GRID faces (tools/calibrate_av_offsets.py, docs/build.md):
MAX_LAG_S = 2.0  # lags searched: +-2 s; a best lag within EDGE_FRAMES of the end is not trusted
EDGE_FRAMES = 2
MIN_OFFSET_FRAMES = 250  # 10 s of frames with a face and audio before an offset is trusted
HIGHPASS_FRAMES = 7  # both signals minus their 0.28 s running mean: syllables, not drifts
NULL_SHIFTS = 40  # audio circularly shifted this many times by >= 1 s beyond the lag range
NULL_MARGIN_S = 1.0
MIN_SIGNIFICANCE = 3.5  # peak >= null peaks' mean + 3.5 of their standard deviations
STRETCH_FRAMES = 150  # independent 6 s stretches of the session, each estimated on its own
MIN_STRETCH_FRAMES = 50  # a stretch counts when it holds 2 s of frames with the speaker talking
MIN_AGREEING_STRETCHES = 3  # stretches whose own best lag is within AGREE_FRAMES of the offset
AGREE_FRAMES = 2
PEAK_WIDTH_FRAMES = 4  # lags this close to the best belong to its peak
MIN_PEAK_MARGIN = 0.03  # the best lag beats every lag outside its peak by this much
SPEECH_MARGIN_FRAMES = 5  # audio frames within 0.2 s of the speaker's own speech are used
MOUTH_HEIGHT = 0.5  # the mouth box is half as high as the lips are wide


@dataclass
class Timeline:
    """The common span of a session's streams and how far apart they were."""

    n_frames: int
    frame_hz: int
    durations_s: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.frame_hz

    @property
    def n_samples(self) -> int:
        return self.n_frames * samples_per_frame(SAMPLE_RATE, self.frame_hz)

    @property
    def max_mismatch_s(self) -> float:
        values = list(self.durations_s.values())
        return max(values) - min(values) if values else 0.0

    def to_json(self) -> dict:
        return {
            "n_frames": self.n_frames,
            "duration_s": self.duration_s,
            "durations_s": {k: round(v, 4) for k, v in self.durations_s.items()},
            "max_mismatch_s": round(self.max_mismatch_s, 4),
            "warnings": list(self.warnings),
        }


def common_timeline(
    durations_s: Mapping[str, float],
    frame_hz: int = FRAME_HZ,
    warn_above_s: float = MISMATCH_WARN_S,
) -> Timeline:
    """Trim to the shortest stream, in whole frames; warn when streams differ > ``warn_above_s``."""
    if not durations_s:
        raise ValueError("no streams to align")
    shortest = min(durations_s.values())
    n_frames = max(0, math.floor(shortest * frame_hz + 1e-6))
    timeline = Timeline(n_frames, frame_hz, dict(durations_s))
    if timeline.max_mismatch_s > warn_above_s:
        longest = max(durations_s, key=durations_s.get)
        first = min(durations_s, key=durations_s.get)
        timeline.warnings.append(
            f"stream durations differ by {timeline.max_mismatch_s:.2f} s ({first} "
            f"{durations_s[first]:.2f} s, {longest} {durations_s[longest]:.2f} s); "
            f"everything is trimmed to {timeline.duration_s:.2f} s"
        )
    return timeline


# --- per-frame features for the offset -------------------------------------------------


def mouth_activity(
    crops: np.ndarray, present: np.ndarray, preset: str | CropPreset = DEFAULT_CROP
) -> np.ndarray:
    """(F,) how open the mouth looks, in grey levels; NaN without a face.

    The sum of two cues measured in a box around the lips: its darkness relative to the
    whole crop (an open mouth shows a dark cavity; subtracting the crop mean removes
    lighting changes) and its contrast, the standard deviation of its pixels (a cavity
    next to lips and teeth). Darkness alone fails on talkers whose teeth show, where an
    open mouth brightens the box; contrast rises either way. The box is centred where the
    crop ``preset`` puts the mouth (measured on GRID, ``vapdata.faces.crop``), as wide as
    the lips and half as high.
    """
    crops = np.asarray(crops)
    preset = crop_preset(preset)
    size_y, size_x = crops.shape[1:3]
    half_w, half_h = preset.mouth_width / 2, preset.mouth_width * MOUTH_HEIGHT / 2
    rows = slice(int((preset.mouth_row - half_h) * size_y), int((preset.mouth_row + half_h) * size_y))
    cols = slice(int((preset.mouth_col - half_w) * size_x), int((preset.mouth_col + half_w) * size_x))
    whole = crops.reshape(len(crops), -1).mean(axis=1, dtype=np.float64)
    mouth = crops[:, rows, cols].reshape(len(crops), -1)
    activity = (whole - mouth.mean(axis=1, dtype=np.float64) + mouth.std(axis=1, dtype=np.float64)).astype(np.float32)
    activity[~np.asarray(present, bool)] = np.nan
    return activity


def audio_energy(audio: np.ndarray, frame_hz: int = FRAME_HZ) -> np.ndarray:
    """(F,) log RMS energy of mono 16 kHz audio per video frame."""
    per_frame = samples_per_frame(SAMPLE_RATE, frame_hz)
    n = len(audio) // per_frame
    frames = np.asarray(audio[: n * per_frame], np.float64).reshape(n, per_frame)
    return np.log(np.sqrt((frames**2).mean(axis=1)) + 1e-5).astype(np.float32)


# --- the estimate ----------------------------------------------------------------------


@dataclass
class OffsetEstimate:
    """How much later the video is than the audio (seconds; negative: video early).

    ``peak``: correlation at the offset; ``frames``: frames with a face and audio used;
    ``reliable``: the offset passed every check of :func:`estimate_av_offset`, else
    ``reason`` says which failed and the offset is not a fact (never applied).
    """

    offset_s: float
    peak: float
    frames: int
    reliable: bool
    reason: str = ""

    @property
    def shift_frames(self) -> int:
        """Whole frames to shift the video by (0 when the estimate is not reliable)."""
        return shift_frames(self)

    def to_json(self) -> dict:
        out = {"offset_s": round(self.offset_s, 4), "peak": round(self.peak, 4),
               "frames": self.frames, "reliable": self.reliable}
        if self.reason:
            out["reason"] = self.reason
        return out


def estimate_av_offset(
    activity: np.ndarray,
    energy: np.ndarray,
    frame_hz: int = FRAME_HZ,
    max_lag_s: float = MAX_LAG_S,
    min_frames: int = MIN_OFFSET_FRAMES,
    *,
    speaking: np.ndarray | None = None,
) -> OffsetEstimate:
    """Lag of mouth activity behind audio energy, and whether it can be trusted.

    Both signals are high-passed (minus their running mean over HIGHPASS_FRAMES).
    ``speaking`` (F,) is the speaker's own voice activity on the audio timeline, when
    known: only audio frames within SPEECH_MARGIN_FRAMES of it count, so listening
    stretches (an idle face against the other speaker's cross-talk) do not. The signals
    are correlated (Pearson, frames with a face only) at every lag in +-``max_lag_s``;
    the best lag, refined to sub-frame precision by a parabola, is the offset. It is
    ``reliable`` only when all of these hold (thresholds calibrated on real GRID faces,
    see docs/build.md):

    - at least ``min_frames`` frames with a face and audio;
    - the best lag is not within EDGE_FRAMES of the searched range (the peak may lie beyond);
    - the peak is unique: it beats every lag more than PEAK_WIDTH_FRAMES away by
      MIN_PEAK_MARGIN (a regular speech rhythm gives two near-equal peaks);
    - the peak stands out from chance: it exceeds the mean best correlation of the same
      search with the audio circularly shifted far out of the range (NULL_SHIFTS times)
      by MIN_SIGNIFICANCE of their standard deviations;
    - independent stretches agree: the session is cut into STRETCH_FRAMES stretches,
      each with MIN_STRETCH_FRAMES usable frames is searched on its own, and at least
      MIN_AGREEING_STRETCHES of them, and more than half, find their best lag within
      AGREE_FRAMES of the offset.
    """
    n = min(len(activity), len(energy))
    motion = _highpass(np.asarray(activity[:n], np.float64))
    energy = _own_speech(_highpass(np.asarray(energy[:n], np.float64)), speaking)
    frames = int((~np.isnan(motion) & ~np.isnan(energy)).sum())
    max_lag = int(round(max_lag_s * frame_hz))
    null_shifts = _null_shifts(n, max_lag, int(round(NULL_MARGIN_S * frame_hz)))
    if frames < max(min_frames, 2 * max_lag + 3) or not len(null_shifts):
        return OffsetEstimate(0.0, 0.0, frames, False, f"only {frames} frames with a face and audio")
    scores = _correlation_by_lag(motion, energy, max_lag)
    if np.isnan(scores).all():  # a constant signal (a still picture, digital silence)
        return OffsetEstimate(0.0, 0.0, frames, False, "no variation in the mouth or the audio")
    best = int(np.nanargmax(scores))
    offset = (best - max_lag + _parabolic_peak(scores, best)) / frame_hz
    peak = float(scores[best])
    reason = _doubt(motion, energy, scores, best, max_lag, null_shifts)
    return OffsetEstimate(offset, peak, frames, not reason, reason)


def _own_speech(energy: np.ndarray, speaking: np.ndarray | None) -> np.ndarray:
    """``energy`` with frames away from the speaker's own speech set to NaN (all kept when unknown)."""
    if speaking is None:
        return energy
    talking = np.zeros(len(energy), bool)
    given = np.asarray(speaking, bool)[: len(energy)]
    talking[: len(given)] = given
    width = 2 * SPEECH_MARGIN_FRAMES + 1
    near = np.convolve(talking.astype(np.float64), np.ones(width), mode="same") > 0
    return np.where(near, energy, np.nan)


def _doubt(
    motion: np.ndarray, energy: np.ndarray, scores: np.ndarray, best: int, max_lag: int, null_shifts: np.ndarray
) -> str:
    """Why the peak at index ``best`` of ``scores`` is not trusted ("" when it is)."""
    if min(best, len(scores) - 1 - best) < EDGE_FRAMES:
        return "best lag at the end of the searched range"
    outside = np.abs(np.arange(len(scores)) - best) > PEAK_WIDTH_FRAMES
    if not scores[best] - _highest(scores[outside]) >= MIN_PEAK_MARGIN:
        return "two lags correlate almost equally well (a regular rhythm?)"
    null = np.array([_highest(_correlation_by_lag(motion, np.roll(energy, s), max_lag)) for s in null_shifts])
    significance = (scores[best] - null.mean()) / max(float(null.std()), 1e-9)
    if not significance >= MIN_SIGNIFICANCE:
        return f"peak not above chance ({significance:.1f} sd of shifted-audio peaks, need {MIN_SIGNIFICANCE:g})"
    lags = _stretch_best_lags(motion, energy, max_lag)
    agreeing = int((np.abs(lags - best) <= AGREE_FRAMES).sum())
    if agreeing < MIN_AGREEING_STRETCHES or 2 * agreeing <= len(lags):
        return (f"only {agreeing} of {len(lags)} independent stretches agree on the offset "
                f"(need {MIN_AGREEING_STRETCHES} and more than half)")
    return ""


def _stretch_best_lags(motion: np.ndarray, energy: np.ndarray, max_lag: int) -> np.ndarray:
    """Best lag index of each STRETCH_FRAMES stretch with MIN_STRETCH_FRAMES usable frames.

    A stretch's audio frames are correlated with the mouth at every lag (the mouth may
    lie outside the stretch); stretches do not share audio frames, so they are
    independent estimates of the same offset.
    """
    usable = ~np.isnan(motion) & ~np.isnan(energy)
    lags = []
    for start in range(0, len(energy), STRETCH_FRAMES):
        end = min(start + STRETCH_FRAMES, len(energy))
        if usable[start:end].sum() < MIN_STRETCH_FRAMES:
            continue
        window = slice(max(start - max_lag, 0), min(end + max_lag, len(energy)))
        own = np.full(window.stop - window.start, np.nan)
        own[start - window.start : end - window.start] = energy[start:end]
        scores = _correlation_by_lag(motion[window], own, max_lag)
        if not np.isnan(scores).all():
            lags.append(int(np.nanargmax(scores)))
    return np.array(lags, int)


def _highest(scores: np.ndarray) -> float:
    """The largest defined score; NaN when none is (no overlap of a face and audio)."""
    defined = scores[~np.isnan(scores)]
    return float(defined.max()) if defined.size else float("nan")


def _highpass(signal: np.ndarray, width: int = HIGHPASS_FRAMES) -> np.ndarray:
    """``signal`` minus its running mean over ``width`` frames, NaN (no face) left out and kept."""
    valid = ~np.isnan(signal)
    window = np.ones(width)
    sums = np.convolve(np.where(valid, signal, 0.0), window, mode="same")
    counts = np.convolve(valid.astype(np.float64), window, mode="same")
    out = signal - sums / np.maximum(counts, 1.0)
    out[counts <= width // 2] = np.nan  # too few neighbours for a mean
    return out


def _null_shifts(n: int, max_lag: int, margin: int) -> np.ndarray:
    """Circular shifts of the audio that put every searched lag >= ``margin`` frames off the truth."""
    low, high = max_lag * 2 + margin, n - max_lag * 2 - margin
    return np.linspace(low, high, NULL_SHIFTS).astype(int) if high > low else np.zeros(0, int)


def _correlation_by_lag(motion: np.ndarray, energy: np.ndarray, max_lag: int) -> np.ndarray:
    """Pearson correlation of motion[t + lag] with energy[t] for lag in -max_lag..max_lag.

    Only frames where both are defined count; computed for all lags at once from
    masked cross-correlations (FFT) of the sums Pearson needs. NaN where fewer than 3
    frames overlap or a side is constant.
    """
    valid_m, valid_e = ~np.isnan(motion), ~np.isnan(energy)
    m, e = np.where(valid_m, motion, 0.0), np.where(valid_e, energy, 0.0)
    vm, ve = valid_m.astype(np.float64), valid_e.astype(np.float64)
    size = 1 << int(np.ceil(np.log2(2 * len(motion) + 1)))

    def xcorr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        full = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
        return np.concatenate([full[size - max_lag :], full[: max_lag + 1]])

    count = np.round(xcorr(vm, ve))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_m, mean_e = xcorr(m, ve) / count, xcorr(vm, e) / count
        cov = xcorr(m, e) / count - mean_m * mean_e
        var_m = xcorr(m * m, ve) / count - mean_m**2
        var_e = xcorr(vm, e * e) / count - mean_e**2
        scores = cov / np.sqrt(var_m * var_e)
    constant = (count < 3) | (var_m <= 1e-12 * np.maximum(1.0, mean_m**2)) | (var_e <= 1e-12 * np.maximum(1.0, mean_e**2))
    scores[constant | ~np.isfinite(scores)] = np.nan
    return scores


def _parabolic_peak(scores: np.ndarray, best: int) -> float:
    """Sub-sample position of a peak from its two neighbours (0 at the edges)."""
    if not 0 < best < len(scores) - 1:
        return 0.0
    left, centre, right = scores[best - 1 : best + 2]
    denominator = left - 2 * centre + right
    if not np.isfinite(denominator) or denominator == 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / denominator, -0.5, 0.5))


class OffsetTracks:
    """Both speakers' mouth activity and audio energy over a whole session, filled span by span.

    A build reads its session one chunk at a time; the offset is estimated once every
    frame has been seen (:meth:`estimates`), so it rests on the whole session, not on its
    first chunk. Memory: four floats per frame.
    """

    def __init__(self, n_frames: int, crop: str | CropPreset = DEFAULT_CROP) -> None:
        self.crop = crop
        self.activity = np.full((2, n_frames), np.nan, np.float32)
        self.energy = np.full((2, n_frames), np.nan, np.float32)

    def add(self, start_frame: int, faces: np.ndarray, present: np.ndarray, audio: np.ndarray) -> None:
        """Frames from ``start_frame``: crops (2, n, H, W), face flags (n, 2), 16 kHz audio (2, samples)."""
        n = min(faces.shape[1], self.activity.shape[1] - start_frame)
        for speaker in (0, 1):
            span = slice(start_frame, start_frame + n)
            self.activity[speaker, span] = mouth_activity(faces[speaker, :n], present[:n, speaker], self.crop)
            self.energy[speaker, span] = audio_energy(audio[speaker])[:n]

    def estimates(self, speaking: np.ndarray | None = None) -> list[OffsetEstimate]:
        """Each speaker's offset, given its voice activity ``speaking`` (n_frames, 2) when known."""
        return [
            estimate_av_offset(self.activity[s], self.energy[s],
                               speaking=None if speaking is None else speaking[:, s])
            for s in (0, 1)
        ]


def shift_frames(estimate: OffsetEstimate, frame_hz: int = FRAME_HZ) -> int:
    """Whole frames by which to delay the video start so it lines up with the audio (0 unless reliable)."""
    return int(round(estimate.offset_s * frame_hz)) if estimate.reliable else 0


def unapplied_shift_warnings(estimates: Sequence[OffsetEstimate], speakers: Sequence[str]) -> list[str]:
    """Report lines for the speakers whose video ``--av-shift`` leaves alone (unreliable estimate)."""
    return [
        f"speaker {speaker}: A/V offset not reliable ({estimate.reason}); its video is not shifted"
        for speaker, estimate in zip(speakers, estimates)
        if not estimate.reliable
    ]


def describe_offsets(records: Sequence[Mapping] | None, speakers: Sequence[str]) -> str:
    """One line part for ``inspect``: reliable offsets as numbers, the others marked unreliable."""
    if not records:
        return "A/V offsets not recorded"
    parts = []
    for speaker, record in zip(speakers, records):
        if record.get("reliable"):
            parts.append(f"{speaker} {record['offset_s']:+.2f} s")
        else:
            parts.append(f"{speaker} unreliable (best guess {record['offset_s']:+.2f} s)")
    return "A/V offsets " + ", ".join(parts)
