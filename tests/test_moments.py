"""Predicted moments: hysteresis, minimum duration, and one tracker for files and live streams."""

from __future__ import annotations

import numpy as np
import pytest

from vapmodel.predict import PredictionTable
from vapmodel.predicted_events import (
    MomentRules,
    MomentTracker,
    moments_report,
    predicted_moments,
)

THRESHOLDS = {"shift_hold": 0.5, "short_long": 0.5, "shift_prediction": 0.6, "backchannel_prediction": 0.6}


def monologue(n: int = 500, seed: int = 0) -> PredictionTable:
    """A speaks alone for 20 s; B's p_future and p_now hover at their 0.6 threshold (noise ±0.04)."""
    rng = np.random.default_rng(seed)
    va = np.tile(np.array([[0.9, 0.05]], np.float32), (n, 1))
    hover = (0.6 + rng.uniform(-0.04, 0.04, n)).astype(np.float32)
    p = np.full((n, 2), 0.2, np.float32)
    p[:, 1] = hover
    return PredictionTable(25, p.copy(), p.copy(), va, np.ones((n, 2), bool))


def kinds(moments) -> list[str]:
    return [m.kind for m in moments]


def test_a_score_hovering_at_its_threshold_is_one_moment_not_one_per_crossing() -> None:
    table = monologue()
    crossings = int(np.sum(np.diff((table.p_future[:, 1] >= 0.6).astype(int)) == 1))
    assert crossings > 50  # what the rules without hysteresis counted: a new stretch each time
    moments = predicted_moments(table, THRESHOLDS)
    assert kinds(moments) == ["pred_backchannel", "pred_shift"]
    assert all(m.start <= 4 and m.end == len(table) and m.speaker == 1 for m in moments)
    no_margin = predicted_moments(table, THRESHOLDS, MomentRules(score_margin=0.0, min_duration_s=0.0))
    assert sum(m.kind == "pred_shift" for m in no_margin) == crossings + (table.p_future[0, 1] >= 0.6)


def test_a_stretch_shorter_than_the_minimum_duration_is_no_moment() -> None:
    table = monologue()
    table.p_future[:, 1] = table.p_now[:, 1] = 0.2
    table.p_future[100:104, 1] = 0.9  # 4 frames = 0.16 s < 0.2 s
    table.p_future[200:205, 1] = 0.9  # 5 frames = 0.2 s: counted, announced at its 5th frame
    (moment,) = predicted_moments(table, THRESHOLDS)
    assert (moment.kind, moment.start, moment.frame, moment.end) == ("pred_shift", 200, 204, 205)
    assert moment.score == pytest.approx(0.9)


def test_the_score_must_fall_below_the_threshold_by_the_margin_to_end_a_stretch() -> None:
    table = monologue()
    table.p_now[:, 1] = 0.2
    table.p_future[:, 1] = 0.2
    table.p_future[100:300, 1] = np.tile([0.62, 0.56], 100)  # dips below 0.6 but not below 0.55
    table.p_future[300:310, 1] = 0.54  # below 0.55: the stretch ends at 300
    table.p_future[310:400, 1] = 0.7  # a new one
    moments = predicted_moments(table, THRESHOLDS)
    assert [(m.start, m.end) for m in moments] == [(100, 300), (310, 400)]


def test_voice_activity_has_hysteresis_too() -> None:
    """A's VA dipping to 0.45 every sixth frame while it talks does not break its turn."""
    table = monologue()
    table.va[:, 0] = np.tile([0.55] * 5 + [0.45], 84)[: len(table)]
    table.p_now[:, 1] = 0.2
    table.p_future[:, 1] = 0.9  # B is about to take the turn all along
    (moment,) = predicted_moments(table, THRESHOLDS)
    assert (moment.kind, moment.start, moment.end) == ("pred_shift", 0, len(table))
    flicker = predicted_moments(table, THRESHOLDS, MomentRules(va_margin=0.0))
    assert len(flicker) > 70  # without it A stops at every dip, and each 5-frame stretch counts


def test_a_live_tracker_announces_the_same_moments_frame_by_frame() -> None:
    table = monologue(seed=3)
    table.va[250:262] = 0.05  # A pauses 0.48 s: a shift/hold decision
    table.va[262:, :] = [[0.05, 0.9]]  # then B talks: an onset
    offline = predicted_moments(table, THRESHOLDS)
    tracker, live = MomentTracker(THRESHOLDS, 25), []
    for t in range(len(table)):
        for moment in tracker.step(table.p_now[t], table.p_future[t], table.va[t]):
            assert moment.frame == t and moment.end is None  # announced causally, still open
            live.append((moment.kind, moment.start, moment.speaker, moment.frame))
    assert live == [(m.kind, m.start, m.speaker, m.frame) for m in offline]
    assert {"shift", "long"} <= set(kinds(offline)) or {"hold", "long"} <= set(kinds(offline))
    tracker.reset()
    assert tracker.frame == 0 and tracker.holder == -1 and not tracker.stretches


def test_the_report_records_the_rules_and_their_settings() -> None:
    report = moments_report(monologue(), THRESHOLDS, "test thresholds")
    assert report["settings"] == {"va_on": 0.5, "va_margin": 0.1, "score_margin": 0.05, "min_duration_s": 0.2,
                                  "metric_time_s": 0.2}  # fmt: skip
    assert report["counts"]["pred_shift"] == 1 and report["thresholds_from"] == "test thresholds"
    assert report["events"][0]["end_s"] == 20.0


def test_bad_rule_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="out of range"):
        MomentRules(va_margin=0.6)
    with pytest.raises(ValueError, match="lack"):
        MomentTracker({"shift_hold": 0.5}, 25)
