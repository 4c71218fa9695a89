"""Turn-taking moments a model predicts from its own outputs, at a run's tuned thresholds.

There is no ground truth on a new recording, so who speaks comes from the model's own
VA probabilities (a speaker is active when ``va >= 0.5``) and the *holder* is the last
speaker who spoke alone; the other one is the listener. Each rule reads the same score,
at the same threshold, as the event it is scored on (docs/objective-and-events.md):

- ``shift`` / ``hold``: once a mutual silence after the holder's speech has lasted
  ``metric_time`` (0.2 s), shift to the listener if its ``p_now`` >= the S/H threshold,
  else hold (the holder keeps the turn).
- ``pred_shift``: while the holder speaks alone, each stretch where the listener's
  ``p_future`` >= the S-pred threshold (a turn shift is coming).
- ``pred_backchannel``: while the holder speaks alone, each stretch where the listener's
  ``p_now`` >= the BC-pred threshold (a backchannel fits now).
- ``long`` / ``short``: where the listener starts speaking alone after the holder, long
  (a new turn) if its ``p_future`` >= the S/L threshold, else short (a backchannel).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vapdata.constants import SPEAKER_KEYS
from vapdata.dialog import STATE_SILENCE
from vapdata.events import (
    EVENT_TYPES,
    EventConfig,
    find_islands,
    session_dialog_states,
    solo_speaker,
)
from vapmodel.metrics import FIXED_THRESHOLD
from vapmodel.predict import PredictionTable

DEFAULT_EVENTS = EventConfig()
VA_ACTIVE = 0.5  # a speaker is taken as speaking when its VA probability reaches this
RULES = {
    "shift": "mutual silence after the holder: listener's p_now >= shift_hold threshold after metric_time",
    "hold": "mutual silence after the holder: listener's p_now < shift_hold threshold after metric_time",
    "pred_shift": "holder speaks alone and listener's p_future >= shift_prediction threshold",
    "pred_backchannel": "holder speaks alone and listener's p_now >= backchannel_prediction threshold",
    "long": "listener starts speaking alone and its p_future >= short_long threshold",
    "short": "listener starts speaking alone and its p_future < short_long threshold",
}


@dataclass(frozen=True)
class Moment:
    """One predicted moment: frames [start, end), the speaker it is about, its decision frame and score."""

    kind: str
    start: int
    end: int
    speaker: int
    frame: int
    score: float

    def to_json(self, frame_hz: int) -> dict[str, Any]:
        return {
            "type": self.kind, "speaker": SPEAKER_KEYS[self.speaker], "start_s": self.start / frame_hz,
            "end_s": self.end / frame_hz, "time_s": self.frame / frame_hz, "frame": self.frame,
            "score": round(self.score, 6),
        }  # fmt: skip


def predicted_moments(
    table: PredictionTable, thresholds: dict[str, float], config: EventConfig = DEFAULT_EVENTS
) -> list[Moment]:
    """Every predicted moment of a session, in time order (see the module docstring)."""
    state = session_dialog_states((table.va >= VA_ACTIVE).astype(np.uint8))
    solo = solo_speaker(state)
    holder = last_solo_speaker(solo)
    moments = [
        *shift_hold_moments(table, state, holder, thresholds["shift_hold"], config.frames(table.frame_hz).metric_time),
        *listener_stretches(table.p_future, solo, thresholds["shift_prediction"], "pred_shift"),
        *listener_stretches(table.p_now, solo, thresholds["backchannel_prediction"], "pred_backchannel"),
        *onset_moments(table, solo, holder, thresholds["short_long"]),
    ]
    return sorted(moments, key=lambda m: (m.frame, m.kind))


def last_solo_speaker(solo: np.ndarray) -> np.ndarray:
    """Per frame, the last speaker (0/1) who spoke alone up to and including it; −1 before anyone."""
    index = np.where(solo >= 0, np.arange(len(solo)), -1)
    last = np.maximum.accumulate(index) if len(index) else index
    return np.where(last >= 0, solo[np.maximum(last, 0)], -1)


def shift_hold_moments(
    table: PredictionTable, state: np.ndarray, holder: np.ndarray, threshold: float, wait: int
) -> list[Moment]:
    """Shift or hold for each mutual silence after a holder that lasts longer than ``wait`` frames."""
    islands = find_islands(state)
    moments = []
    for start, length, value in zip(islands.start, islands.length, islands.value):
        before = holder[start - 1] if start > 0 else -1
        if value != STATE_SILENCE or before < 0 or length <= wait:
            continue
        listener, decision = 1 - before, start + wait
        score = float(table.p_now[decision, listener])
        shift = score >= threshold
        moments.append(Moment("shift" if shift else "hold", int(start), int(start + length),
                              listener if shift else int(before), int(decision), score))  # fmt: skip
    return moments


def listener_stretches(probs: np.ndarray, solo: np.ndarray, threshold: float, kind: str) -> list[Moment]:
    """Stretches where the other speaker talks alone and the listener's ``probs`` reach ``threshold``."""
    moments = []
    for listener in (0, 1):
        islands = find_islands((solo == 1 - listener) & (probs[:, listener] >= threshold))
        for start, length, value in zip(islands.start, islands.length, islands.value):
            if value:
                score = float(probs[start : start + length, listener].max())
                moments.append(Moment(kind, int(start), int(start + length), listener, int(start), score))
    return moments


def onset_moments(table: PredictionTable, solo: np.ndarray, holder: np.ndarray, threshold: float) -> list[Moment]:
    """Long or short at each frame where a speaker starts talking alone after the other one held the turn."""
    onsets = np.flatnonzero((solo[1:] >= 0) & (holder[:-1] >= 0) & (solo[1:] != holder[:-1])) + 1
    moments = []
    for onset in onsets:
        speaker = int(solo[onset])
        end = onset + int(np.argmax(np.append(solo[onset:] != speaker, True)))
        score = float(table.p_future[onset, speaker])
        moments.append(Moment("long" if score >= threshold else "short", int(onset), int(end), speaker, int(onset), score))
    return moments


def run_thresholds(run_dir: Path) -> tuple[dict[str, float], str]:
    """A run's tuned event thresholds and where they come from (else 0.5 for all, saying so).

    `vapmodel evaluate` records them in its JSON report (``meta.thresholds``, tuned on the
    validation split), by default ``RUN/eval_<split>.json``, or wherever ``--out`` put it
    inside the run directory: every JSON report there is read, eval_test.json first, then
    the newest.
    """
    reports = sorted(Path(run_dir).glob("*.json"), key=lambda p: (p.name != "eval_test.json", -p.stat().st_mtime))
    for path in reports:
        try:
            meta = json.loads(path.read_text()).get("meta", {})
        except (OSError, json.JSONDecodeError, AttributeError):
            continue
        thresholds, tuned_on = meta.get("thresholds") or {}, meta.get("tuned_on")
        if tuned_on and all(name in thresholds for name in EVENT_TYPES):
            split = tuned_on.get("split", "val") if isinstance(tuned_on, dict) else tuned_on
            return {name: float(thresholds[name]) for name in EVENT_TYPES}, f"{path} (tuned on {split})"
    fixed = {name: FIXED_THRESHOLD for name in EVENT_TYPES}
    return fixed, f"fixed {FIXED_THRESHOLD}: no evaluation report with tuned thresholds in {run_dir} (run `vapmodel evaluate` first)"


def moments_report(table: PredictionTable, thresholds: dict[str, float], source: str) -> dict[str, Any]:
    """The JSON of `vapmodel predict --events`: thresholds, rules, counts and every moment."""
    moments = predicted_moments(table, thresholds)
    counts = {kind: sum(m.kind == kind for m in moments) for kind in RULES}
    return {
        "frame_hz": table.frame_hz, "n_frames": len(table), "thresholds": thresholds, "thresholds_from": source,
        "va_active": VA_ACTIVE, "rules": RULES, "counts": counts,
        "events": [m.to_json(table.frame_hz) for m in moments],
    }  # fmt: skip
