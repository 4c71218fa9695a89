"""Turn-taking moments a model predicts from its own outputs, at a run's tuned thresholds.

There is no ground truth on a new recording, so who speaks comes from the model's own
VA probabilities and the *holder* is the last speaker who spoke alone; the other one is
the listener. Each rule reads the same score, at the same threshold, as the event it is
scored on (docs/objective-and-events.md):

- ``shift`` / ``hold``: once a mutual silence after the holder's speech has lasted
  ``metric_time`` (0.2 s), shift to the listener if its ``p_now`` >= the S/H threshold,
  else hold (the holder keeps the turn).
- ``pred_shift``: while the holder speaks alone, each stretch where the listener's
  ``p_future`` reaches the S-pred threshold (a turn shift is coming).
- ``pred_backchannel``: while the holder speaks alone, each stretch where the listener's
  ``p_now`` reaches the BC-pred threshold (a backchannel fits now).
- ``long`` / ``short``: where the listener starts speaking alone after the holder, long
  (a new turn) if its ``p_future`` >= the S/L threshold, else short (a backchannel).

A score hovering at its threshold must not start a new moment on every crossing, so both
decisions have hysteresis (:class:`MomentRules`): a speaker starts speaking at ``va >=
va_on`` and stops below ``va_on - va_margin``; a stretch starts at its threshold, lasts
while the score stays at or above ``threshold - score_margin``, and counts only once it
has lasted ``min_duration_s`` (it is announced then: its decision frame). Every rule
reads only the current and past frames, so :class:`MomentTracker` runs them one frame
at a time: `vapmodel predict --events` runs it over a whole table, `vapmodel serve`
over each live stream (the page shows what it announces), with the same results.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vapdata.constants import SPEAKER_KEYS
from vapdata.events import EVENT_TYPES, EventConfig
from vapmodel.metrics import FIXED_THRESHOLD
from vapmodel.predict import PredictionTable

DEFAULT_EVENTS = EventConfig()
RULES = {
    "shift": "mutual silence after the holder: listener's p_now >= shift_hold threshold after metric_time",
    "hold": "mutual silence after the holder: listener's p_now < shift_hold threshold after metric_time",
    "pred_shift": "holder speaks alone and listener's p_future >= shift_prediction threshold "
                  "(hysteresis: lasts while >= threshold - score_margin; counted from min_duration_s)",
    "pred_backchannel": "holder speaks alone and listener's p_now >= backchannel_prediction threshold "
                        "(hysteresis: lasts while >= threshold - score_margin; counted from min_duration_s)",
    "long": "listener starts speaking alone and its p_future >= short_long threshold",
    "short": "listener starts speaking alone and its p_future < short_long threshold",
}  # fmt: skip
STRETCHES = {"pred_shift": ("p_future", "shift_prediction"), "pred_backchannel": ("p_now", "backchannel_prediction")}


@dataclass(frozen=True)
class MomentRules:
    """The hysteresis and minimum duration of the moment rules (module docstring)."""

    va_on: float = 0.5  # a speaker starts speaking when its VA probability reaches this ...
    va_margin: float = 0.1  # ... and stops when it falls below va_on - va_margin
    score_margin: float = 0.05  # a stretch lasts while its score stays >= threshold - score_margin
    min_duration_s: float = 0.2  # a stretch shorter than this is no moment
    metric_time_s: float = DEFAULT_EVENTS.metric_time  # shift/hold: decided after this much mutual silence

    def __post_init__(self) -> None:
        if not (0 < self.va_on <= 1 and 0 <= self.va_margin < self.va_on and 0 <= self.score_margin < 1
                and self.min_duration_s >= 0 and self.metric_time_s >= 0):  # fmt: skip
            raise ValueError(f"moment rules out of range: {self}")


DEFAULT_RULES = MomentRules()


@dataclass
class Moment:
    """One predicted moment: frames [start, end) (end None: still open), its speaker, decision frame and score."""

    kind: str
    start: int
    end: int | None
    speaker: int
    frame: int
    score: float

    def to_json(self, frame_hz: int) -> dict[str, Any]:
        return {
            "type": self.kind, "speaker": SPEAKER_KEYS[self.speaker], "start_s": self.start / frame_hz,
            "end_s": None if self.end is None else self.end / frame_hz, "time_s": self.frame / frame_hz,
            "frame": self.frame, "score": round(self.score, 6),
        }  # fmt: skip


@dataclass
class _Stretch:
    """A candidate stretch of one listener's score: counted once it lasts ``min_frames``."""

    start: int
    best: float
    moment: Moment | None = None


@dataclass
class MomentTracker:
    """The moment rules, one frame at a time; :meth:`step` returns the moments decided at that frame.

    A moment is returned at its decision frame with ``end`` None; its ``end`` (and, for a
    stretch, its best ``score``) is filled in as later frames close it.
    """

    thresholds: dict[str, float]
    frame_hz: int
    rules: MomentRules = DEFAULT_RULES
    frame: int = 0
    active: list[bool] = field(default_factory=lambda: [False, False])
    holder: int = -1
    solo: int = -1
    silence: int = 0  # mutual-silence frames so far (0: someone speaks)
    open: dict[str, Moment | None] = field(default_factory=dict)  # shift/hold and long/short in progress
    stretches: dict[tuple[str, int], _Stretch | None] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [name for name in EVENT_TYPES if name not in self.thresholds]
        if missing:
            raise ValueError(f"moment thresholds lack {', '.join(missing)}")
        self.min_frames = max(1, round(self.rules.min_duration_s * self.frame_hz))
        self.wait = int(self.rules.metric_time_s * self.frame_hz)

    def reset(self) -> None:
        """A new stream: frame 0, nobody speaking, nothing open."""
        fresh = MomentTracker(self.thresholds, self.frame_hz, self.rules)
        self.__dict__.update(fresh.__dict__)

    def step(self, p_now, p_future, va) -> list[Moment]:
        """Advance by one frame of outputs (each (2,) per speaker); the moments decided now."""
        t, scores = self.frame, {"p_now": p_now, "p_future": p_future}
        self._update_speakers(va)
        decided = [*self._shift_or_hold(t, p_now), *self._onset(t, p_future)]
        for kind, (score_name, threshold_name) in STRETCHES.items():
            for listener in (0, 1):
                decided += self._stretch(kind, listener, t, float(scores[score_name][listener]), self.thresholds[threshold_name])
        self.frame += 1
        return sorted(decided, key=lambda m: m.kind)

    def announce(self, out) -> list[dict[str, Any]]:
        """:meth:`step` with a streaming output; the moments decided at its frame as JSON (``end_s`` null)."""
        return [m.to_json(self.frame_hz) for m in self.step(out.p_now, out.p_future, out.va)]

    def finish(self) -> None:
        """Close what is still open at the end of the stream."""
        for moment in [*self.open.values(), *(s.moment for s in self.stretches.values() if s)]:
            if moment is not None and moment.end is None:
                moment.end = self.frame

    def _update_speakers(self, va) -> None:
        on, off = self.rules.va_on, self.rules.va_on - self.rules.va_margin
        self.active = [bool(v >= (off if was else on)) for v, was in zip(np.asarray(va, float), self.active)]
        self.previous_holder = self.holder
        self.solo = self.active.index(True) if sum(self.active) == 1 else -1
        if self.solo >= 0:
            self.holder = self.solo
        self.silence = self.silence + 1 if not any(self.active) else 0

    def _shift_or_hold(self, t: int, p_now) -> list[Moment]:
        """Shift or hold once a mutual silence after a holder has lasted past ``wait`` frames."""
        current = self.open.get("silence")
        if current is not None and self.silence == 0:
            current.end, self.open["silence"] = t, None
        if self.silence != self.wait + 1 or self.holder < 0:
            return []
        listener, score = 1 - self.holder, float(p_now[1 - self.holder])
        shift = score >= self.thresholds["shift_hold"]
        moment = Moment("shift" if shift else "hold", t - self.wait, None, listener if shift else self.holder, t, score)
        self.open["silence"] = moment
        return [moment]

    def _onset(self, t: int, p_future) -> list[Moment]:
        """Long or short where a speaker starts talking alone after the other one held the turn."""
        current = self.open.get("onset")
        if current is not None and self.solo != current.speaker:
            current.end, self.open["onset"] = t, None
        if self.solo < 0 or self.previous_holder < 0 or self.solo == self.previous_holder:
            return []
        score = float(p_future[self.solo])
        moment = Moment("long" if score >= self.thresholds["short_long"] else "short", t, None, self.solo, t, score)
        self.open["onset"] = moment
        return [moment]

    def _stretch(self, kind: str, listener: int, t: int, score: float, threshold: float) -> list[Moment]:
        """One listener's stretch of ``score``: entered at ``threshold``, left below it by the margin."""
        key, stretch = (kind, listener), self.stretches.get((kind, listener))
        eligible = self.solo == 1 - listener
        if stretch is not None and (not eligible or score < threshold - self.rules.score_margin):
            if stretch.moment is not None:
                stretch.moment.end = t
            stretch = self.stretches[key] = None
        if stretch is None:
            if not (eligible and score >= threshold):
                return []
            stretch = self.stretches[key] = _Stretch(t, score)
        stretch.best = max(stretch.best, score)
        if stretch.moment is not None:
            stretch.moment.score = stretch.best
            return []
        if t - stretch.start + 1 < self.min_frames:
            return []
        stretch.moment = Moment(kind, stretch.start, None, listener, t, stretch.best)
        return [stretch.moment]


def predicted_moments(table: PredictionTable, thresholds: dict[str, float], rules: MomentRules = DEFAULT_RULES) -> list[Moment]:
    """Every predicted moment of a session, in decision order: :class:`MomentTracker` over the table."""
    tracker = MomentTracker(thresholds, table.frame_hz, rules)
    moments = [m for t in range(len(table)) for m in tracker.step(table.p_now[t], table.p_future[t], table.va[t])]
    tracker.finish()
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


def rules_json(thresholds: dict[str, float], source: str, rules: MomentRules = DEFAULT_RULES) -> dict[str, Any]:
    """What every moment report and the server's hello say about the rules."""
    return {"thresholds": thresholds, "thresholds_from": source, "settings": asdict(rules), "rules": RULES}


def moments_report(
    table: PredictionTable, thresholds: dict[str, float], source: str, rules: MomentRules = DEFAULT_RULES
) -> dict[str, Any]:
    """The JSON of `vapmodel predict --events`: thresholds, rules, counts and every moment."""
    moments = predicted_moments(table, thresholds, rules)
    counts = {kind: sum(m.kind == kind for m in moments) for kind in RULES}
    return {
        "frame_hz": table.frame_hz, "n_frames": len(table), **rules_json(thresholds, source, rules),
        "counts": counts, "events": [m.to_json(table.frame_hz) for m in moments],
    }  # fmt: skip

