"""Turn-taking events: the reference output on real VA, every rule on hand-made VA, samples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import fixture_va

from vapdata.events import (
    EVENT_KEYS,
    EventConfig,
    balance_events,
    event_samples,
    extract_events,
    fill_pauses,
    find_islands,
    floor_transfer_offsets,
    region_frames,
    session_stats,
)

RATES = [50, 25]
FIXTURE_KEYS = {key: key for key in EVENT_KEYS} | {
    "bc_negative_regions": "pred_backchannel_neg_regions"
}


def frames_at(hz: int):
    return EventConfig().frames(hz)


def build_va(n: int, spans: list[tuple[int, int, int]]) -> np.ndarray:
    """VA (n, 2) with frames [start, end) of channel set for each (start, end, channel)."""
    va = np.zeros((n, 2), dtype=np.uint8)
    for start, end, channel in spans:
        va[start:end, channel] = 1
    return va


def turn_change(hz: int, gap: int, next_speaker: int, **kw: int) -> tuple[np.ndarray, dict]:
    """A speaks 3 s, silence of ``gap`` frames, then ``next_speaker`` speaks; silence after.

    The silence starts at 5 s unless ``silence_start`` is given; ``pre``/``post`` set the
    solo stretches around it (frames).
    """
    f = frames_at(hz)
    start = kw.get("silence_start", 5 * hz)
    pre = kw.get("pre", 3 * hz)
    post = kw.get("post", int(1.5 * hz))
    onset = start + gap
    va = build_va(
        onset + post + 4 * hz, [(start - pre, start, 0), (onset, onset + post, next_speaker)]
    )
    return va, {"start": start, "onset": onset, "f": f}


# --- the reference code's output on real NoXi VA ------------------------------------------


def fixture_sessions(noxi_va_dir: Path) -> list[Path]:
    folders = sorted(p for p in noxi_va_dir.iterdir() if (p / "reference_events.json").is_file())
    assert len(folders) == 12
    return folders


@pytest.mark.fixtures
def test_fixture_events_match_reference(noxi_va_dir: Path) -> None:
    for folder in fixture_sessions(noxi_va_dir):
        va = np.load(folder / "reference_labels.npz")["va"]
        reference = json.loads((folder / "reference_events.json").read_text())
        assert reference["meta"]["max_frame"] == len(va) - 100
        events = extract_events(va, frame_hz=50)  # max_frame defaults to N − horizon
        assert set(events) == set(EVENT_KEYS)
        for key, ref_key in FIXTURE_KEYS.items():
            expected = [tuple(region) for region in reference["events"][ref_key]]
            assert events[key] == expected, f"{folder.name}: {key}"


@pytest.mark.fixtures
def test_fixture_events_at_25_hz_agree_with_50_hz(noxi_va_dir: Path) -> None:
    """The same speech at 25 Hz gives the same events at half the frame index (±1 frame)."""
    folder = fixture_sessions(noxi_va_dir)[0]
    events25 = extract_events(fixture_va(folder, frame_hz=25), frame_hz=25)
    reference = json.loads((folder / "reference_events.json").read_text())["events"]
    for key in ("shift", "long", "backchannel"):
        ref = {(start / 2, speaker) for start, _, speaker in reference[key]}
        found = [
            any(abs(start - s) <= 1 and speaker == c for s, c in ref)
            for start, _, speaker in events25[key]
        ]
        assert len(found) >= 0.9 * len(ref) and np.mean(found) >= 0.95, key


# --- building blocks ------------------------------------------------------------------------


def test_find_islands() -> None:
    islands = find_islands(np.array([1, 1, 0, 0, 0, 3, 1]))
    assert islands.start.tolist() == [0, 2, 5, 6]
    assert islands.length.tolist() == [2, 3, 1, 1]
    assert islands.value.tolist() == [1, 0, 3, 1]
    assert len(find_islands(np.array([])).start) == 0


def test_fill_pauses_only_between_same_speaker_with_no_other_speech() -> None:
    va = build_va(40, [(0, 5, 0), (8, 12, 0), (15, 20, 0), (15, 16, 1), (25, 30, 1)])
    filled = fill_pauses(va)
    assert filled[5:8, 0].all()  # A → silence → A: filled
    assert not filled[12:15, 0].any()  # A → silence → A+B overlap: not a pure A→A pause
    assert not filled[20:25].any()  # A → silence → B: a shift, never filled
    np.testing.assert_array_equal(filled[:, 1], va[:, 1])


# --- shift / hold / long / prediction regions ------------------------------------------------


@pytest.mark.parametrize("hz", RATES)
def test_shift_with_long_and_prediction(hz: int) -> None:
    va, t = turn_change(hz, gap=int(0.4 * hz), next_speaker=1)
    f, start, onset = t["f"], t["start"], t["onset"]
    events = extract_events(va, hz)
    assert events["shift"] == [(start, onset, 1)]
    assert events["hold"] == []
    assert events["long"] == [(onset, onset + f.long_onset_region, 1)]
    assert events["pred_shift"] == [(start - f.prediction_region, start, 1)]
    assert events["pred_hold"] == []
    assert f.prediction_region == int(0.5 * hz) and f.long_onset_region == int(0.2 * hz)


@pytest.mark.parametrize("hz", RATES)
def test_hold(hz: int) -> None:
    va, t = turn_change(hz, gap=int(0.4 * hz), next_speaker=0)
    f, start, onset = t["f"], t["start"], t["onset"]
    events = extract_events(va, hz)
    assert events["hold"] == [(start, onset, 0)]
    assert events["pred_hold"] == [(start - f.prediction_region, start, 0)]
    assert events["shift"] == events["long"] == events["pred_shift"] == []


@pytest.mark.parametrize("hz", RATES)
def test_too_short_silence(hz: int) -> None:
    f = frames_at(hz)
    assert f.min_silence == int(0.25 * hz)  # 12 at 50 Hz, 6 at 25 Hz
    va, _ = turn_change(hz, gap=f.min_silence - 1, next_speaker=1)
    assert extract_events(va, hz)["shift"] == []
    va, _ = turn_change(hz, gap=f.min_silence, next_speaker=1)
    assert len(extract_events(va, hz)["shift"]) == 1


@pytest.mark.parametrize("hz", RATES)
def test_overlap_transitions_never_count(hz: int) -> None:
    start = 5 * hz
    va = build_va(12 * hz, [(2 * hz, start, 0), (start - hz // 5, start + 2 * hz, 1)])
    events = extract_events(va, hz)
    assert events["shift"] == events["hold"] == events["pred_shift"] == []


@pytest.mark.parametrize("hz", RATES)
def test_min_context(hz: int) -> None:
    f = frames_at(hz)
    assert f.min_context == 3 * hz
    gap = int(0.4 * hz)
    va, _ = turn_change(hz, gap, 1, silence_start=f.min_context - 1, pre=f.min_context - 1)
    assert extract_events(va, hz)["shift"] == []
    va, _ = turn_change(hz, gap, 1, silence_start=f.min_context, pre=f.min_context)
    events = extract_events(va, hz)
    assert len(events["shift"]) == 1
    # the prediction region would start before min_context: dropped
    assert events["pred_shift"] == []


@pytest.mark.parametrize("hz", RATES)
def test_pre_and_post_conditions(hz: int) -> None:
    f = frames_at(hz)
    gap = int(0.4 * hz)
    va, _ = turn_change(hz, gap, 1, pre=f.sh_pre_cond - 1)
    assert extract_events(va, hz)["shift"] == []  # A not active for the whole 1 s before
    va, t = turn_change(hz, gap, 1)
    va[t["start"] - hz // 2, 1] = 1  # B active inside the 1 s before the silence
    assert extract_events(va, hz)["shift"] == []
    va, _ = turn_change(hz, gap, 1, post=f.sh_post_cond - 1)
    assert extract_events(va, hz)["shift"] == []  # B not active for 1 s from the onset
    va, _ = turn_change(hz, gap, 1, post=f.sh_post_cond)
    events = extract_events(va, hz)
    assert len(events["shift"]) == 1 and len(events["long"]) == 1


@pytest.mark.parametrize("hz", RATES)
def test_filled_pauses_satisfy_conditions_but_not_long_or_prediction(hz: int) -> None:
    f = frames_at(hz)
    start, gap, pause = 5 * hz, int(0.4 * hz), 2
    onset = start + gap
    short = f.prediction_region - 1  # raw solo stretch just under the prediction region
    spans = [
        (start - 2 * hz, start - short - pause, 0),  # A, short own pause, A again
        (start - short, start, 0),
        (onset, onset + hz // 2, 1),  # B: 0.5 s, short own pause, 1 s
        (onset + hz // 2 + pause, onset + 2 * hz, 1),
    ]
    va = build_va(onset + 6 * hz, spans)
    events = extract_events(va, hz)
    assert events["shift"] == [(start, onset, 1)]  # conditions hold on filled VA
    assert events["long"] == []  # raw solo stretch after the onset < 1 s
    assert events["pred_shift"] == []  # raw solo stretch before the silence < 0.5 s


@pytest.mark.parametrize("hz", RATES)
def test_max_frame(hz: int) -> None:
    va, t = turn_change(hz, gap=int(0.4 * hz), next_speaker=1)
    assert extract_events(va, hz, max_frame=t["start"])["shift"] == []
    assert len(extract_events(va, hz, max_frame=t["start"] + 1)["shift"]) == 1


# --- backchannels and their negatives --------------------------------------------------------


def monologue_with_blip(hz: int, blip: int, before: int | None = None) -> tuple[np.ndarray, int]:
    """A speaks 1–20 s; B says ``blip`` frames at 8 s (B silent ``before`` frames ahead)."""
    bc = 8 * hz
    spans = [(hz, 20 * hz, 0), (bc, bc + blip, 1)]
    if before is not None:
        spans.append((bc - before - hz // 2, bc - before, 1))
    return build_va(24 * hz, spans), bc


@pytest.mark.parametrize("hz", RATES)
def test_backchannel_and_prediction(hz: int) -> None:
    f = frames_at(hz)
    blip = hz // 2
    va, bc = monologue_with_blip(hz, blip)
    events = extract_events(va, hz)
    assert events["backchannel"] == [(bc, bc + blip, 1)]
    assert events["pred_backchannel"] == [(bc - f.prediction_region, bc, 1)]
    assert events["shift"] == events["hold"] == []


@pytest.mark.parametrize("hz", RATES)
def test_backchannel_duration_and_silence_rules(hz: int) -> None:
    f = frames_at(hz)
    assert (
        len(extract_events(monologue_with_blip(hz, f.bc_max_duration)[0], hz)["backchannel"]) == 1
    )
    too_long = monologue_with_blip(hz, f.bc_max_duration + 1)[0]
    assert extract_events(too_long, hz)["backchannel"] == []
    blip = hz // 2
    enough, bc = monologue_with_blip(hz, blip, before=f.bc_pre_silence)
    assert (bc, bc + blip, 1) in extract_events(enough, hz)["backchannel"]
    too_close, bc = monologue_with_blip(hz, blip, before=f.bc_pre_silence - 1)
    assert (bc, bc + blip, 1) not in extract_events(too_close, hz)["backchannel"]
    va, bc = monologue_with_blip(hz, hz // 2)
    va[bc + hz // 2 + f.bc_post_silence - 1, 1] = 1  # B speaks again inside the 1 s after
    assert extract_events(va, hz)["backchannel"] == []


@pytest.mark.parametrize("hz", RATES)
def test_backchannel_min_context(hz: int) -> None:
    f = frames_at(hz)
    va = build_va(12 * hz, [(0, 10 * hz, 0), (f.min_context - 1, f.min_context + hz // 2, 1)])
    assert extract_events(va, hz)["backchannel"] == []
    va = build_va(12 * hz, [(0, 10 * hz, 0), (f.min_context, f.min_context + hz // 2, 1)])
    events = extract_events(va, hz)
    assert len(events["backchannel"]) == 1
    assert events["pred_backchannel"] == []  # its prediction region starts before 3 s


@pytest.mark.parametrize("hz", RATES)
def test_backchannel_negative_regions(hz: int) -> None:
    f = frames_at(hz)
    blip = hz // 2
    va, bc = monologue_with_blip(hz, blip)
    n = len(va)
    max_frame = n - 2 * hz
    regions = extract_events(va, hz, max_frame=max_frame)["bc_negative_regions"]
    # A's solo stretches of filled VA: [1 s, 8 s) and [8.5 s, 20 s); B listens
    first = (max(hz + f.bc_negative_pad_left, f.min_context), bc - f.bc_negative_pad_right, 1)
    second = (
        bc + blip + f.bc_negative_pad_left,
        min(20 * hz - f.bc_negative_pad_right, max_frame),
        1,
    )
    assert regions == [first, second]
    clipped = extract_events(va, hz, max_frame=bc + blip + f.bc_negative_pad_left + 5)
    assert clipped["bc_negative_regions"] == [first]  # second would be < 0.5 s after clipping


# --- balancing and samples ------------------------------------------------------------------


def toy_events() -> dict:
    return {
        "shift": [(10, 12, 1)],
        "hold": [(20, 22, 0), (30, 33, 1), (40, 41, 0)],
        "long": [(12, 13, 1)],
        "pred_shift": [(5, 10, 1)],
        "pred_hold": [(15, 20, 0), (25, 30, 1)],
        "backchannel": [(50, 52, 0)],
        "pred_backchannel": [(45, 50, 0)],
        "bc_negative_regions": [(60, 80, 1), (90, 95, 0)],
    }


def test_region_frames() -> None:
    frames, speakers = region_frames([(3, 6, 1), (10, 12, 0)], n_frames=11)
    assert frames.tolist() == [3, 4, 5, 10]
    assert speakers.tolist() == [1, 1, 1, 0]


def test_event_samples_use_the_right_speaker_and_probability() -> None:
    n = 100
    p_now = np.stack([np.full(n, 0.2), np.full(n, 0.7)], axis=1)
    p_future = np.stack([np.full(n, 0.1), np.full(n, 0.6)], axis=1)
    samples = event_samples(toy_events(), p_now, p_future, frame_hz=10, seed=0)
    sh = samples["shift_hold"]
    # shift: p_now of next speaker B; holds: 1 − p_now of the holder
    assert sh.preds.tolist() == pytest.approx([0.7] * 2 + [0.8] * 2 + [0.3] * 3 + [0.8])
    assert sh.labels.tolist() == [1, 1, 0, 0, 0, 0, 0, 0]
    sp = samples["shift_prediction"]
    assert sp.preds.tolist() == pytest.approx([0.6] * 5 + [0.9] * 5 + [0.4] * 5)
    assert sp.labels.tolist() == [1] * 5 + [0] * 10
    sl = samples["short_long"]
    assert sl.preds.tolist() == pytest.approx([0.6, 0.1, 0.1]) and sl.labels.tolist() == [1, 0, 0]
    bc = samples["backchannel_prediction"]
    window = EventConfig().frames(10).prediction_region  # 5 frames at 10 Hz
    assert bc.labels.tolist() == [1] * 5 + [0] * (2 * window)
    assert bc.preds.tolist() == pytest.approx([0.2] * 5 + [0.7] * window + [0.2] * window)


def test_negative_windows_are_seeded_and_inside_regions() -> None:
    events = toy_events()
    a = balance_events(events, seed=3, frame_hz=10, n_negatives=6)
    b = balance_events(events, seed=3, frame_hz=10, n_negatives=6)
    assert a == b
    assert len(a["bc_negative"]) == 6
    for start, end, listener in a["bc_negative"]:
        assert end - start == 5
        assert any(
            s <= start and end <= e and c == listener for s, e, c in events["bc_negative_regions"]
        )
    starts = {w[0] for seed in range(20) for w in balance_events(events, seed, 10)["bc_negative"]}
    assert len(starts) > 3  # the window position is random
    p = np.full((100, 2), 0.5)
    s1 = event_samples(events, p, p, frame_hz=10, seed=1)["backchannel_prediction"]
    s2 = event_samples(events, p, p, frame_hz=10, seed=1)["backchannel_prediction"]
    np.testing.assert_array_equal(s1.preds, s2.preds)


def test_balance_subsamples_holds() -> None:
    events = toy_events()
    balanced = balance_events(events, seed=0, frame_hz=10)
    assert len(balanced["hold"]) == len(events["shift"])
    assert set(balanced["hold"]) <= set(events["hold"])
    assert len(balanced["pred_hold"]) == len(events["pred_shift"])
    assert len(balanced["bc_negative"]) == len(events["pred_shift"])  # reference default
    assert events["hold"] == toy_events()["hold"]  # input untouched


# --- session statistics ---------------------------------------------------------------------


def test_floor_transfer_offsets_and_stats() -> None:
    hz = 50
    va = build_va(20 * hz, [(0, 200, 0), (220, 400, 1), (390, 600, 0), (610, 700, 0)])
    offsets = floor_transfer_offsets(va, hz)
    assert offsets.tolist() == pytest.approx([0.4, -0.2])  # gap A→B, overlap B→A
    stats = session_stats(va, hz)
    assert stats["speaking_time_s"] == pytest.approx([(200 + 210 + 90) / hz, 180 / hz])
    assert stats["floor_transfer_summary"]["count"] == 2
    assert stats["floor_transfer_summary"]["overlap_fraction"] == 0.5
    assert set(stats["event_counts"]) == set(EVENT_KEYS)
    json.dumps(stats)  # dataset cards store it as JSON


@pytest.mark.fixtures
def test_fixture_session_stats_count_reference_events(noxi_va_dir: Path) -> None:
    folder = noxi_va_dir / "Paris_01"
    va = np.load(folder / "reference_labels.npz")["va"]
    reference = json.loads((folder / "reference_events.json").read_text())["events"]
    stats = session_stats(va, 50)
    assert stats["event_counts"]["shift"] == len(reference["shift"])
    assert stats["floor_transfer_summary"]["count"] >= len(reference["shift"])
