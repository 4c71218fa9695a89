"""Zero-shot turn-taking events from voice activity, and their (prediction, label) samples.

Extraction is deterministic and runs once per session on the full VA (N, 2): shifts,
holds, long onsets, shift/hold prediction regions, backchannels, backchannel prediction
regions and the regions that backchannel negatives are drawn from. Random balancing and
negative sampling are separate, seeded steps. Definitions: ``docs/objective-and-events.md``;
the reference code's output on real NoXi VA (the tests' ``noxi_va`` fixtures) is the
tie-breaker and the tests match it exactly. Numpy only: dataset tools (``vapdata inspect``) count events without loading torch.

Every region is a ``(start, end_exclusive, speaker)`` tuple of frames; the speaker is the
next speaker (shift/hold/long/prediction), the backchanneler, or the listener (negatives).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numpy as np

from vapdata.dialog import (
    DEFAULT_BIN_TIMES,
    STATE_BOTH,
    STATE_ONLY_A,
    STATE_ONLY_B,
    STATE_SILENCE,
    bin_frames,
    dialog_state,
)

Region = tuple[int, int, int]
Events = dict[str, list[Region]]
# The scored event types, in report order (keys of event_samples)
EVENT_TYPES = ("shift_hold", "short_long", "shift_prediction", "backchannel_prediction")
NEGATIVE_WINDOWS_KEY = "bc_negative"  # sampled BC-pred negatives, added by balance_events

EVENT_KEYS = (
    "shift",
    "hold",
    "long",
    "pred_shift",
    "pred_hold",
    "backchannel",
    "pred_backchannel",
    "bc_negative_regions",
)
LISTENER_KEYS = ("bc_negative_regions",)  # regions labelled with the listener, not the speaker


@dataclass(frozen=True)
class EventConfig:
    """Event settings in seconds (reference defaults); frames via ``int(t * frame_hz)``."""

    min_context: float = 3.0
    metric_time: float = 0.2
    metric_pad: float = 0.05
    sh_pre_cond: float = 1.0
    sh_post_cond: float = 1.0
    prediction_region: float = 0.5
    long_onset_condition: float = 1.0
    long_onset_region: float = 0.2
    bc_pre_silence: float = 1.0
    bc_post_silence: float = 1.0
    bc_max_duration: float = 1.0
    bc_negative_pad_left: float = 1.0
    bc_negative_pad_right: float = 2.0

    @property
    def min_silence(self) -> float:
        """Shortest silence that counts for shift/hold: metric time + pad."""
        return self.metric_time + self.metric_pad

    def frames(self, frame_hz: float) -> EventFrames:
        """All durations in frames at ``frame_hz`` (truncated Python-float products)."""
        values = {name: int(seconds * frame_hz) for name, seconds in asdict(self).items()}
        values["min_silence"] = int(self.min_silence * frame_hz)
        return EventFrames(**values)


EventFrames = NamedTuple(  # functional form: its fields are derived from EventConfig's
    "EventFrames", [(f.name, int) for f in fields(EventConfig)] + [("min_silence", int)]
)
EventFrames.__doc__ = """:class:`EventConfig` converted to frames: the same fields, plus ``min_silence``."""


class Islands(NamedTuple):
    """Run-length encoding of a 1-D sequence: start frame, length and value of each run."""

    start: np.ndarray
    length: np.ndarray
    value: np.ndarray

    @property
    def end(self) -> np.ndarray:
        return self.start + self.length


# --- building blocks ------------------------------------------------------------------------


def find_islands(x: np.ndarray) -> Islands:
    """Runs of equal values in a 1-D array (vectorised)."""
    x = np.asarray(x)
    if len(x) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Islands(empty, empty, x[:0])
    change = np.flatnonzero(x[1:] != x[:-1]) + 1
    start = np.concatenate([[0], change]).astype(np.int64)
    length = np.diff(np.concatenate([start, [len(x)]])).astype(np.int64)
    return Islands(start, length, x[start])


def session_dialog_states(va: np.ndarray) -> np.ndarray:
    """Per-frame dialog state of VA (N, 2): 0 only A, 1 silence, 2 both, 3 only B."""
    return dialog_state(va[:, 0], va[:, 1])


def solo_speaker(state: np.ndarray) -> np.ndarray:
    """Speaker index 0/1 for only-A/only-B states, −1 otherwise."""
    return np.where(state == STATE_ONLY_A, 0, np.where(state == STATE_ONLY_B, 1, -1))


def pause_triads(islands: Islands) -> np.ndarray:
    """Indices i of dialog-state islands forming onlyX → silence → onlyY (i = the silence)."""
    speaker = solo_speaker(islands.value)
    middle = np.arange(1, len(islands.value) - 1)
    keep = (
        (islands.value[middle] == STATE_SILENCE)
        & (speaker[middle - 1] >= 0)
        & (speaker[middle + 1] >= 0)
    )
    return middle[keep]


def fill_pauses(va: np.ndarray) -> np.ndarray:
    """VA with every silence between two solo stretches of the same speaker filled as speech."""
    filled = np.array(va, dtype=np.uint8, copy=True)
    islands = find_islands(session_dialog_states(va))
    speaker = solo_speaker(islands.value)
    for i in pause_triads(islands):
        if speaker[i - 1] == speaker[i + 1]:
            filled[islands.start[i] : islands.end[i], speaker[i - 1]] = 1
    return filled


class ActivityCounter:
    """Active-frame counts of any span per speaker in O(1), from a cumulative sum."""

    def __init__(self, va: np.ndarray) -> None:
        self.cumsum = np.zeros((len(va) + 1, va.shape[1]), dtype=np.int64)
        np.cumsum(va, axis=0, out=self.cumsum[1:])
        self.n_frames = len(va)

    def count(self, start: np.ndarray, end: np.ndarray, speaker: np.ndarray) -> np.ndarray:
        """Active frames of ``speaker`` in [start, end), spans clipped to the session."""
        start = np.clip(start, 0, self.n_frames)
        end = np.clip(end, 0, self.n_frames)
        return self.cumsum[end, speaker] - self.cumsum[start, speaker]

    def solo(self, start: np.ndarray, end: np.ndarray, speaker: np.ndarray) -> np.ndarray:
        """True where ``speaker`` is active in every frame of [start, end) and the other in none."""
        inside = (start >= 0) & (end <= self.n_frames)
        own = self.count(start, end, speaker)
        other = self.count(start, end, 1 - speaker)
        return inside & (own == end - start) & (other == 0)


def _regions(start: np.ndarray, end: np.ndarray, speaker: np.ndarray) -> list[Region]:
    return [(int(s), int(e), int(c)) for s, e, c in zip(start, end, speaker)]


def sort_regions(regions: list[Region], by_listener: bool = False) -> list[Region]:
    """The reference's order: by speaker, then time; negatives by the floor holder, then time."""
    if by_listener:
        return sorted(regions, key=lambda r: (1 - r[2], r[0], r[1]))
    return sorted(regions, key=lambda r: (r[2], r[0], r[1]))


# --- shift / hold -------------------------------------------------------------------------


class Pauses(NamedTuple):
    """Silences between solo stretches that pass the shift/hold conditions."""

    silence_start: np.ndarray
    onset: np.ndarray
    previous: np.ndarray  # speaker before the silence
    following: np.ndarray  # speaker after the silence
    pre_solo: np.ndarray  # frames of the previous speaker's solo island before the silence
    post_solo: np.ndarray  # frames of the next speaker's solo island from the onset

    def select(self, keep: np.ndarray) -> Pauses:
        return Pauses(*(field[keep] for field in self))


def find_pauses(va: np.ndarray, filled: np.ndarray, frames: EventFrames, max_frame: int) -> Pauses:
    """onlyX → silence → onlyY silences kept by the duration, context and solo conditions
    (the solo conditions read ``filled``, the VA of :func:`fill_pauses`)."""
    islands = find_islands(session_dialog_states(va))
    i = pause_triads(islands)
    speaker = solo_speaker(islands.value)
    pauses = Pauses(
        silence_start=islands.start[i],
        onset=islands.end[i],
        previous=speaker[i - 1],
        following=speaker[i + 1],
        pre_solo=islands.length[i - 1],
        post_solo=islands.length[i + 1],
    )
    counter = ActivityCounter(filled)
    start, onset = pauses.silence_start, pauses.onset
    keep = (
        (onset - start >= frames.min_silence)
        & (start >= frames.min_context)
        & (start < max_frame)
        & counter.solo(start - frames.sh_pre_cond, start, pauses.previous)
        & counter.solo(onset, onset + frames.sh_post_cond, pauses.following)
    )
    return pauses.select(keep)


def silence_regions(pauses: Pauses) -> list[Region]:
    """The whole silence [silence_start, onset) of each pause, labelled with the next speaker."""
    return _regions(pauses.silence_start, pauses.onset, pauses.following)


def long_regions(shifts: Pauses, frames: EventFrames) -> list[Region]:
    """[onset, onset + long region) of shifts whose new solo stretch is long enough."""
    keep = shifts.post_solo >= frames.long_onset_condition
    onset = shifts.onset[keep]
    return _regions(onset, onset + frames.long_onset_region, shifts.following[keep])


def prediction_regions(pauses: Pauses, frames: EventFrames) -> list[Region]:
    """The prediction-region frames before each silence when the solo stretch before covers it."""
    start = pauses.silence_start - frames.prediction_region
    keep = (pauses.pre_solo >= frames.prediction_region) & (start >= frames.min_context)
    return _regions(start[keep], pauses.silence_start[keep], pauses.following[keep])


def shift_hold_events(va: np.ndarray, filled: np.ndarray, frames: EventFrames, max_frame: int) -> Events:
    """shift, hold, long, pred_shift and pred_hold regions of one session."""
    pauses = find_pauses(va, filled, frames, max_frame)
    is_shift = pauses.previous != pauses.following
    shifts, holds = pauses.select(is_shift), pauses.select(~is_shift)
    return {
        "shift": silence_regions(shifts),
        "hold": silence_regions(holds),
        "long": long_regions(shifts, frames),
        "pred_shift": prediction_regions(shifts, frames),
        "pred_hold": prediction_regions(holds, frames),
    }


# --- backchannels -------------------------------------------------------------------------


def find_backchannels(filled: np.ndarray, frames: EventFrames, max_frame: int) -> list[Region]:
    """Short own-speech stretches with long own silence on both sides, per speaker."""
    regions: list[Region] = []
    for speaker in (0, 1):
        islands = find_islands(filled[:, speaker])
        i = np.arange(1, len(islands.value) - 1)
        keep = (
            (islands.value[i] == 1)
            & (islands.length[i] <= frames.bc_max_duration)
            & (islands.length[i - 1] >= frames.bc_pre_silence)
            & (islands.length[i + 1] >= frames.bc_post_silence)
            & (islands.start[i] >= frames.min_context)
            & (islands.start[i] < max_frame)
        )
        i = i[keep]
        regions += _regions(islands.start[i], islands.end[i], np.full(len(i), speaker))
    return regions


def backchannel_prediction_regions(backchannels: list[Region], frames: EventFrames) -> list[Region]:
    """The prediction-region frames before each backchannel onset."""
    return [
        (start - frames.prediction_region, start, speaker)
        for start, _, speaker in backchannels
        if start - frames.prediction_region >= frames.min_context
    ]


def backchannel_negative_regions(
    filled: np.ndarray, frames: EventFrames, max_frame: int
) -> list[Region]:
    """Listener regions inside long solo stretches of filled VA, away from their edges."""
    islands = find_islands(session_dialog_states(filled))
    speaker = solo_speaker(islands.value)
    pad_left, pad_right = frames.bc_negative_pad_left, frames.bc_negative_pad_right
    long_enough = (speaker >= 0) & (islands.length >= pad_left + pad_right)
    start = np.maximum(islands.start + pad_left, frames.min_context)
    end = np.minimum(islands.end - pad_right, max_frame)
    keep = long_enough & (end - start >= frames.prediction_region)
    return _regions(start[keep], end[keep], 1 - speaker[keep])


def backchannel_events(filled: np.ndarray, frames: EventFrames, max_frame: int) -> Events:
    """backchannel, pred_backchannel and bc_negative_regions of one session (from the VA of
    :func:`fill_pauses`)."""
    backchannels = find_backchannels(filled, frames, max_frame)
    return {
        "backchannel": backchannels,
        "pred_backchannel": backchannel_prediction_regions(backchannels, frames),
        "bc_negative_regions": backchannel_negative_regions(filled, frames, max_frame),
    }


# --- public entry point -------------------------------------------------------------------


def default_max_frame(n_frames: int, frame_hz: float) -> int:
    """Last frame with a full VAP label: N − horizon (default bins)."""
    return n_frames - sum(bin_frames(DEFAULT_BIN_TIMES, frame_hz))


def extract_events(
    va: np.ndarray,
    frame_hz: float,
    max_frame: int | None = None,
    config: EventConfig | None = None,
) -> Events:
    """All turn-taking event regions of one session's VA (N, 2), deterministic.

    ``max_frame`` defaults to N − horizon (the frames that have a VAP label). Each value
    is a list of ``(start, end_exclusive, speaker)`` in the reference's order (see
    :func:`sort_regions`).
    """
    va = np.asarray(va)
    if va.ndim != 2 or va.shape[1] != 2:
        raise ValueError(f"VA must be (N, 2) for one session, got {va.shape}")
    va = (va > 0).astype(np.uint8)
    config = config or EventConfig()
    frames = config.frames(frame_hz)
    if max_frame is None:
        max_frame = default_max_frame(len(va), frame_hz)
    filled = fill_pauses(va)  # computed once: both event families read it
    events = {
        **shift_hold_events(va, filled, frames, max_frame),
        **backchannel_events(filled, frames, max_frame),
    }
    return {key: sort_regions(events[key], key in LISTENER_KEYS) for key in EVENT_KEYS}


# --- seeded balancing and negative sampling -----------------------------------------------


def sample_negative_windows(
    regions: list[Region], n: int, window: int, rng: np.random.Generator
) -> list[Region]:
    """``n`` random ``window``-frame spans inside the regions (regions drawn uniformly;
    without replacement while ``n`` does not exceed their number)."""
    usable = [r for r in regions if r[1] - r[0] >= window]
    if n <= 0 or not usable:
        return []
    picks = rng.choice(len(usable), size=n, replace=n > len(usable))
    windows = []
    for k in picks:
        start, end, listener = usable[k]
        first = int(rng.integers(start, end - window + 1))
        windows.append((first, first + window, listener))
    return sort_regions(windows, by_listener=True)


def subsample(regions: list[Region], n: int, rng: np.random.Generator) -> list[Region]:
    """At most ``n`` of the regions, drawn without replacement, original order kept."""
    if len(regions) <= n:
        return list(regions)
    keep = np.sort(rng.choice(len(regions), size=n, replace=False))
    return [regions[k] for k in keep]


def balance_events(
    events: Events,
    seed: int,
    frame_hz: float,
    config: EventConfig | None = None,
    n_negatives: int | None = None,
) -> Events:
    """The reference's class balancing, seeded: holds subsampled to the number of shifts,
    pred_hold to the number of pred_shift, and ``n_negatives`` (default: the number of
    pred_shift, as the reference) BC-pred negative windows sampled from the negative
    regions into ``events["bc_negative"]``. Evaluation does not balance by default."""
    rng = np.random.default_rng(seed)
    frames = (config or EventConfig()).frames(frame_hz)
    balanced = dict(events)
    balanced["hold"] = subsample(events["hold"], len(events["shift"]), rng)
    balanced["pred_hold"] = subsample(events["pred_hold"], len(events["pred_shift"]), rng)
    n = len(events["pred_shift"]) if n_negatives is None else n_negatives
    balanced[NEGATIVE_WINDOWS_KEY] = sample_negative_windows(
        events["bc_negative_regions"], n, frames.prediction_region, rng
    )
    return balanced


# --- (prediction, label) samples ----------------------------------------------------------


class EventSamples(NamedTuple):
    """Per-frame predictions (probability of the positive class) and 0/1 labels."""

    preds: np.ndarray
    labels: np.ndarray

    @classmethod
    def concatenate(cls, parts: list[EventSamples]) -> EventSamples:
        if not parts:
            return cls(np.zeros(0), np.zeros(0, dtype=np.int64))
        return cls(
            np.concatenate([p.preds for p in parts]), np.concatenate([p.labels for p in parts])
        )


def region_frames(regions: list[Region], n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of the regions and its speaker (vectorised); frames >= n_frames dropped."""
    if not regions:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    start, end, speaker = np.asarray(regions, dtype=np.int64).T
    lengths = end - start
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    frames = np.repeat(start, lengths) + offsets
    speakers = np.repeat(speaker, lengths)
    inside = frames < n_frames
    return frames[inside], speakers[inside]


def speaker_probs(regions: list[Region], probs: np.ndarray) -> np.ndarray:
    """probs[t, speaker] for every frame t of the regions."""
    frames, speakers = region_frames(regions, len(probs))
    return probs[frames, speakers]


def two_class_samples(positive: np.ndarray, negative: np.ndarray) -> EventSamples:
    """Samples from the positive-class probabilities of positive and negative frames."""
    preds = np.concatenate([positive, negative]).astype(np.float64)
    labels = np.concatenate([np.ones(len(positive)), np.zeros(len(negative))]).astype(np.int64)
    return EventSamples(preds, labels)


def event_samples(
    events: Events,
    p_now: np.ndarray,
    p_future: np.ndarray,
    frame_hz: float,
    config: EventConfig | None = None,
    seed: int = 0,
) -> dict[str, EventSamples]:
    """(prediction, label) samples per event type from one session's events and model output.

    ``p_now``/``p_future`` (N, 2) are per-frame next-speaker probabilities. Every frame of
    a region is one sample. BC-pred negatives are ``events["bc_negative"]`` when
    :func:`balance_events` made them, else one seeded random window per negative region.
    Frames beyond the probabilities are dropped.
    """
    negatives = events.get(NEGATIVE_WINDOWS_KEY)
    if negatives is None:
        frames = (config or EventConfig()).frames(frame_hz)
        regions = events["bc_negative_regions"]
        rng = np.random.default_rng(seed)
        negatives = sample_negative_windows(regions, len(regions), frames.prediction_region, rng)
    return {
        "shift_hold": two_class_samples(
            speaker_probs(events["shift"], p_now), 1 - speaker_probs(events["hold"], p_now)
        ),
        "short_long": two_class_samples(
            speaker_probs(events["long"], p_future),
            speaker_probs(events["backchannel"], p_future),
        ),
        "shift_prediction": two_class_samples(
            speaker_probs(events["pred_shift"], p_future),
            1 - speaker_probs(events["pred_hold"], p_future),
        ),
        "backchannel_prediction": two_class_samples(
            speaker_probs(events["pred_backchannel"], p_now), speaker_probs(negatives, p_now)
        ),
    }


# --- session statistics for dataset cards -------------------------------------------------


def floor_transfer_offsets(va: np.ndarray, frame_hz: float) -> np.ndarray:
    """Seconds from one speaker's end to the other's start at each direct speaker change.

    Changes onlyX → silence → onlyY give gaps (positive), onlyX → both → onlyY overlaps
    (negative); other sequences are not counted.
    """
    islands = find_islands(session_dialog_states(np.asarray(va)))
    speaker = solo_speaker(islands.value)
    i = np.arange(1, len(islands.value) - 1)
    middle = islands.value[i]
    change = (speaker[i - 1] >= 0) & (speaker[i + 1] >= 0) & (speaker[i - 1] != speaker[i + 1])
    i = i[change & ((middle == STATE_SILENCE) | (middle == STATE_BOTH))]
    sign = np.where(islands.value[i] == STATE_SILENCE, 1.0, -1.0)
    return sign * islands.length[i] / frame_hz


def session_stats(
    va: np.ndarray,
    frame_hz: float,
    config: EventConfig | None = None,
    max_frame: int | None = None,
) -> dict:
    """The numbers a dataset card shows for one session, from VA (N, 2) alone (JSON-ready)."""
    va = (np.asarray(va) > 0).astype(np.uint8)
    events = extract_events(va, frame_hz, max_frame, config)
    offsets = floor_transfer_offsets(va, frame_hz)
    states = np.bincount(session_dialog_states(va), minlength=4) / frame_hz
    return {
        "n_frames": int(len(va)),
        "frame_hz": frame_hz,
        "duration_s": len(va) / frame_hz,
        "speaking_time_s": [float(t) for t in va.sum(axis=0) / frame_hz],
        "state_time_s": {
            "only_a": float(states[STATE_ONLY_A]),
            "silence": float(states[STATE_SILENCE]),
            "both": float(states[STATE_BOTH]),
            "only_b": float(states[STATE_ONLY_B]),
        },
        "event_counts": {key: len(regions) for key, regions in events.items()},
        "floor_transfer_offsets_s": [float(x) for x in offsets],
        "floor_transfer_summary": offset_summary(offsets),
    }


def offset_summary(offsets: np.ndarray) -> dict:
    """Count, overlap share and quartiles of floor-transfer offsets (None when there are none)."""
    if len(offsets) == 0:
        return dict.fromkeys(("overlap_fraction", "median_s", "q25_s", "q75_s"), None) | {
            "count": 0
        }
    q25, median, q75 = np.percentile(offsets, [25, 50, 75])
    return {
        "count": int(len(offsets)),
        "overlap_fraction": float(np.mean(offsets < 0)),
        "median_s": float(median),
        "q25_s": float(q25),
        "q75_s": float(q75),
    }
