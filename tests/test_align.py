"""vapdata.align: common timeline, mismatch warnings, audio-video offset estimation."""

from __future__ import annotations

import numpy as np
import pytest

from vapdata.align import (
    OffsetEstimate,
    audio_energy,
    common_timeline,
    estimate_av_offset,
    mouth_activity,
    shift_frames,
)


def test_timeline_is_the_shortest_stream_in_whole_frames():
    timeline = common_timeline({"audio_a": 10.03, "audio_b": 10.5, "video_a": 10.2})
    assert timeline.n_frames == 250 and timeline.n_samples == 640 * 250
    assert timeline.warnings == []


def test_mismatch_above_one_second_is_reported():
    timeline = common_timeline({"audio_a": 100.0, "audio_b": 101.5, "video_a": 99.9})
    assert timeline.n_frames == int(99.9 * 25)
    assert len(timeline.warnings) == 1 and "1.60 s" in timeline.warnings[0]


def speech_like(n: int, seed: int) -> np.ndarray:
    """A bursty energy envelope (syllables and pauses) on the 25 fps timeline."""
    rng = np.random.default_rng(seed)
    on = np.repeat(rng.random(n // 5 + 1) > 0.5, 5)[:n].astype(float)
    return np.convolve(on * rng.uniform(0.5, 1.0, n), np.ones(3) / 3, mode="same")


@pytest.mark.parametrize("lag", [-4, 0, 3, 7])
def test_offset_is_recovered_from_lagged_mouth_activity(lag):
    rng = np.random.default_rng(lag + 10)
    energy = speech_like(1500, seed=1)
    activity = np.roll(energy, lag) + rng.normal(0, 0.2, energy.size)
    activity[:10] = np.nan  # frames without a face are ignored
    estimate = estimate_av_offset(activity, np.log(energy + 1e-3))
    assert estimate.reliable
    assert estimate.offset_s == pytest.approx(lag / 25, abs=0.02)
    assert shift_frames(estimate) == lag


def test_too_little_signal_is_not_reliable_and_never_shifts():
    estimate = estimate_av_offset(np.full(1000, np.nan), np.zeros(1000))
    assert not estimate.reliable and shift_frames(estimate) == 0
    assert shift_frames(OffsetEstimate(0.2, 0.05, 1000, False)) == 0


def test_mouth_activity_follows_a_dark_open_mouth_and_skips_missing_faces():
    crops = np.full((4, 112, 112), 150, np.uint8)
    crops[1, 70:95, 35:80] = 30  # open mouth on frame 1
    activity = mouth_activity(crops, np.array([True, True, True, False]))
    assert activity[1] > activity[0] + 10 and activity[0] == pytest.approx(activity[2])
    assert np.isnan(activity[3])


def test_audio_energy_has_one_value_per_frame():
    audio = np.zeros(640 * 10 + 5, np.float32)
    audio[640 * 3 : 640 * 4] = 0.5
    energy = audio_energy(audio)
    assert energy.shape == (10,) and int(np.argmax(energy)) == 3


def test_a_still_picture_gives_an_unreliable_offset_instead_of_an_error():
    still = np.zeros(500, np.float32)  # a frozen video: no mouth activity at all
    energy = np.random.default_rng(0).normal(size=500).astype(np.float32)
    estimate = estimate_av_offset(still, energy)
    assert not estimate.reliable and estimate.shift_frames == 0
