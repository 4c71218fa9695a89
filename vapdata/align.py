"""One timeline per session: common span, duration mismatches, audio-video offsets.

Every stream (both speakers' audio and video) starts at t = 0 and the session is cut to
the shortest one, in whole video frames, so audio samples = 640 x frames by construction.
The audio-video offset of each speaker is estimated by cross-correlating mouth-region
activity (opening and closing) in the face crops with the audio energy of the same
speaker; it is reported, and
applied to the video only when asked (:func:`shift_frames`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from vapdata.shards import FRAME_HZ, SAMPLE_RATE, samples_per_frame

MISMATCH_WARN_S = 1.0
MAX_LAG_S = 1.0
MIN_OFFSET_FRAMES = 250  # 10 s of frames with a face and audio before an offset is trusted
MIN_PEAK_CORRELATION = 0.1
# mouth region of a square face crop with margin: rows and columns as fractions
MOUTH_ROWS = (0.60, 0.90)
MOUTH_COLS = (0.25, 0.75)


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


def mouth_activity(crops: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(F,) how open the mouth looks: mouth-region darkness relative to the crop; NaN without a face.

    An open mouth shows a dark cavity, so the mean of the whole crop minus the mean of
    the mouth region rises and falls with speech; subtracting the crop mean removes
    lighting changes. (Frame-difference motion of the same region was tried first and
    located the offset less accurately on the synthetic corpus: it peaks at both the
    opening and the closing of the mouth.)
    """
    crops = np.asarray(crops)
    size_y, size_x = crops.shape[1:3]
    rows = slice(int(MOUTH_ROWS[0] * size_y), int(MOUTH_ROWS[1] * size_y))
    cols = slice(int(MOUTH_COLS[0] * size_x), int(MOUTH_COLS[1] * size_x))
    whole = crops.reshape(len(crops), -1).mean(axis=1, dtype=np.float64)
    mouth = crops[:, rows, cols].reshape(len(crops), -1).mean(axis=1, dtype=np.float64)
    activity = (whole - mouth).astype(np.float32)
    activity[~np.asarray(present, bool)] = np.nan
    return activity


def audio_energy(audio: np.ndarray, frame_hz: int = FRAME_HZ) -> np.ndarray:
    """(F,) log RMS energy of mono 16 kHz audio per video frame."""
    per_frame = samples_per_frame(SAMPLE_RATE, frame_hz)
    n = len(audio) // per_frame
    frames = np.asarray(audio[: n * per_frame], np.float64).reshape(n, per_frame)
    return np.log(np.sqrt((frames**2).mean(axis=1)) + 1e-5).astype(np.float32)


@dataclass
class OffsetEstimate:
    """How much later the video is than the audio (seconds; negative: video early)."""

    offset_s: float
    correlation: float
    frames_used: int
    reliable: bool

    @property
    def shift_frames(self) -> int:
        """Whole frames to shift the video by (0 when the estimate is not reliable)."""
        return shift_frames(self)

    def to_json(self) -> dict:
        out = asdict(self)
        out["offset_s"] = round(self.offset_s, 4)
        out["correlation"] = round(self.correlation, 4)
        return out


def estimate_av_offset(
    activity: np.ndarray,
    energy: np.ndarray,
    frame_hz: int = FRAME_HZ,
    max_lag_s: float = MAX_LAG_S,
    min_frames: int = MIN_OFFSET_FRAMES,
) -> OffsetEstimate:
    """Lag of mouth activity behind audio energy by normalised cross-correlation.

    The lag with the highest correlation over ±``max_lag_s`` (refined to sub-frame
    precision by a parabola through the peak) is the offset. Frames without a face
    (NaN activity) are left out. Too few frames or a weak peak give ``reliable=False``.
    """
    n = min(len(activity), len(energy))
    motion = np.asarray(activity[:n], np.float64)
    energy = np.asarray(energy[:n], np.float64)
    valid = ~np.isnan(motion) & ~np.isnan(energy)
    max_lag = int(round(max_lag_s * frame_hz))
    if valid.sum() < max(min_frames, 2 * max_lag + 3):
        return OffsetEstimate(0.0, 0.0, int(valid.sum()), False)
    lags = np.arange(-max_lag, max_lag + 1)
    scores = np.array([_lagged_correlation(motion, energy, valid, lag) for lag in lags])
    if np.isnan(scores).all():  # a constant signal (a still picture, digital silence)
        return OffsetEstimate(0.0, 0.0, int(valid.sum()), False)
    best = int(np.nanargmax(scores))
    offset = float(lags[best]) + _parabolic_peak(scores, best)
    peak = float(scores[best])
    reliable = peak >= MIN_PEAK_CORRELATION and 0 < best < len(lags) - 1
    return OffsetEstimate(offset / frame_hz, peak, int(valid.sum()), reliable)


def _lagged_correlation(motion: np.ndarray, energy: np.ndarray, valid: np.ndarray, lag: int) -> float:
    """Pearson correlation of motion[t + lag] with energy[t] over frames valid in both."""
    if lag >= 0:
        m, e, v = motion[lag:], energy[: len(energy) - lag], valid[lag:] & valid[: len(valid) - lag]
    else:
        m, e, v = motion[:lag], energy[-lag:], valid[:lag] & valid[-lag:]
    m, e = m[v], e[v]
    if len(m) < 3 or m.std() == 0 or e.std() == 0:
        return float("nan")
    return float(np.corrcoef(m, e)[0, 1])


def _parabolic_peak(scores: np.ndarray, best: int) -> float:
    """Sub-sample position of a peak from its two neighbours (0 at the edges)."""
    if not 0 < best < len(scores) - 1:
        return 0.0
    left, centre, right = scores[best - 1 : best + 2]
    denominator = left - 2 * centre + right
    if not np.isfinite(denominator) or denominator == 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / denominator, -0.5, 0.5))


def shift_frames(estimate: OffsetEstimate, frame_hz: int = FRAME_HZ) -> int:
    """Whole frames by which to delay the video start so it lines up with the audio."""
    return int(round(estimate.offset_s * frame_hz)) if estimate.reliable else 0
