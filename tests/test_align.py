"""vapdata.align: common timeline, mismatch warnings, audio-video offset estimation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import FAST, FakeFace, FakeMedia, FakeVA, make_session, runs

from vapdata.align import (
    MAX_LAG_S,
    OffsetEstimate,
    audio_energy,
    common_timeline,
    estimate_av_offset,
    mouth_activity,
    shift_frames,
)
from vapdata.build import BuildConfig, build_session
from vapdata.commands.inspect import format_summary
from vapdata.constants import CROP_SIZE
from vapdata.faces.crop import CROP_PRESETS, DEFAULT_CROP
from vapdata.shards import decode_sample, iter_shard_samples

REPO = Path(__file__).resolve().parents[1]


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


@pytest.mark.parametrize("lag", [-12, -4, 0, 3, 7, 30])
def test_offset_is_recovered_from_lagged_mouth_activity(lag):
    rng = np.random.default_rng(lag + 100)
    energy = speech_like(1500, seed=1)
    activity = np.roll(energy, lag) + rng.normal(0, 0.2, energy.size)
    activity[:10] = np.nan  # frames without a face are ignored
    estimate = estimate_av_offset(activity, np.log(energy + 1e-3))
    assert estimate.reliable, estimate.reason
    assert estimate.offset_s == pytest.approx(lag / 25, abs=0.02)
    assert shift_frames(estimate) == lag
    assert estimate.frames == 1500 - 10  # frames with a face and audio
    assert set(estimate.to_json()) == {"offset_s", "peak", "frames", "reliable"}


def test_a_face_missing_for_the_first_half_still_gives_a_reliable_offset():
    energy = speech_like(1000, seed=4)
    activity = np.roll(energy, 5) + np.random.default_rng(4).normal(0, 0.2, energy.size)
    activity[:500] = np.nan  # those stretches hold no usable frame and do not count
    estimate = estimate_av_offset(activity, np.log(energy + 1e-3))
    assert estimate.reliable and shift_frames(estimate) == 5 and estimate.frames == 500


def test_unrelated_signals_are_rarely_reliable():
    """Mouth and audio of different people: the winning lag is flagged (measured: 1 of these 150 is not)."""
    estimates = [
        estimate_av_offset(speech_like(750, seed), np.log(speech_like(750, seed + 1000) + 1e-3))
        for seed in range(150)
    ]
    assert sum(e.reliable for e in estimates) <= 3
    for estimate in (e for e in estimates if not e.reliable):
        assert estimate.reason and shift_frames(estimate) == 0
        assert {"reliable": False, "reason": estimate.reason}.items() <= estimate.to_json().items()


def test_a_lag_beyond_the_searched_range_is_not_reliable():
    energy = speech_like(1500, seed=2)
    lag = int(MAX_LAG_S * 25) + 15
    estimate = estimate_av_offset(np.roll(energy, lag), np.log(energy + 1e-3))
    assert not estimate.reliable and shift_frames(estimate) == 0


def test_too_little_signal_is_not_reliable_and_never_shifts():
    estimate = estimate_av_offset(np.full(1000, np.nan), np.zeros(1000))
    assert not estimate.reliable and shift_frames(estimate) == 0 and "frames" in estimate.reason
    short = speech_like(200, seed=3)  # 8 s: below the 10 s needed
    assert not estimate_av_offset(short, np.log(short + 1e-3)).reliable
    assert shift_frames(OffsetEstimate(0.2, 0.05, 1000, False)) == 0


@pytest.mark.parametrize("preset", ["talknet", "box"])
def test_mouth_activity_follows_a_dark_open_mouth_where_the_preset_puts_it(preset):
    mouth = CROP_PRESETS[preset]
    row, col = int(mouth.mouth_row * 112), int(mouth.mouth_col * 112)
    crops = np.full((4, 112, 112), 150, np.uint8)
    crops[1, row - 4 : row + 5, col - 15 : col + 16] = 30  # open mouth on frame 1
    crops[2, :20] = 30  # dark hair at the top of the crop: not the mouth
    activity = mouth_activity(crops, np.array([True, True, True, False]), preset)
    assert activity[1] > activity[0] + 10
    assert activity[2] < activity[0]  # darker elsewhere only lowers the crop mean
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


def test_real_grid_faces_reliable_offsets_are_right(grid_dir, tmp_path):
    """GRID sessions in sync, with injected lags, with another set's audio, and conversations with
    listening stretches and cross-talk (tools/calibrate_av_offsets.py).

    Every reliable estimate is within 2 frames of the truth; at least half of the in-range
    lags are found (the stretch-agreement rule flags more of the 15-30 s sessions, which hold
    only two to five stretches: measured 8 and 10 of 15); in conversations the best lag is
    right for most talkers and some are found reliably.
    """
    out = tmp_path / "offsets.json"
    subprocess.run([sys.executable, str(REPO / "tools" / "calibrate_av_offsets.py"), str(grid_dir),
                    "--sessions", "3", "--seed", "7", "--json", str(out)], check=True, capture_output=True)
    result = json.loads(out.read_text())
    for label in ("calibration", "held_out"):
        kinds = result[label]["kinds"]
        assert result[label]["reliable_wrong"] == [], label
        found = kinds["sync"]["reliable_right"] + kinds["lag"]["reliable_right"]
        assert found >= 0.5 * (kinds["sync"]["n"] + kinds["lag"]["n"]), (label, kinds)
        assert kinds["beyond"]["reliable_right"] == kinds["mismatch"]["reliable_right"] == 0
        assert kinds["dyadic"]["right"] >= 0.75 * kinds["dyadic"]["n"] and kinds["dyadic"]["reliable_right"] >= 1


class TalkingMedia(FakeMedia):
    """Fake streams where speaker A's mouth follows A's audio with the video LAG frames late;
    speaker B's mouth follows someone else's audio."""

    LAG = 6

    def __init__(self, seconds: float = 24.0) -> None:
        super().__init__(seconds, seconds, seconds)
        n = int(seconds * 25) + 50
        self.envelopes = [speech_like(n, seed=20), speech_like(n, seed=21)]
        self.mouths = [np.roll(self.envelopes[0], self.LAG), speech_like(n, seed=22)]

    def va(self, duration_s):
        """Each speaker's VA where its own audio envelope carries speech (the build uses it)."""
        return FakeVA(tuple([(s / 25, e / 25) for s, e in runs(envelope > 0.2)] for envelope in self.envelopes))

    def audio_blocks(self, speaker):
        noise = np.random.default_rng(speaker).normal(0, 1, len(self.envelopes[speaker]) * 640)
        samples = (noise * (0.01 + 0.3 * np.repeat(self.envelopes[speaker], 640))).astype(np.float32)
        total = int(self.durations_s["audio_" + "ab"[speaker]] * 16000)
        return iter([samples[:total]]), lambda: {"silent": False, "clipped_fraction": 0.0}

    def faces(self, speaker, n_frames, shift_s):
        preset = CROP_PRESETS[DEFAULT_CROP]
        row, col = int(preset.mouth_row * CROP_SIZE), int(preset.mouth_col * CROP_SIZE)
        shift = int(round(shift_s * 25))
        frames = FaceFrames()
        for index in range(n_frames):
            crop = np.full((CROP_SIZE, CROP_SIZE), 150, np.uint8)
            crop[row - 5 : row + 6, col - 20 : col + 21] = 150 - 100 * self.mouths[speaker][index + shift]
            frames.append(FakeFace(crop, True, (0.0, 0.0, 100.0, 100.0)))
        return frames


class FaceFrames(list):
    """A face source: the frames, and the statistics the build reports."""

    stats = {"coverage": 1.0}


def test_build_stores_offsets_and_shifts_only_reliable_ones(tmp_path):
    session = make_session(tmp_path, 7)
    config = BuildConfig(**{**FAST.__dict__, "chunk_s": 20.0, "av_shift": True})
    result = build_session(session, tmp_path / "shards", config, TalkingMedia(), progress=False)
    a, b = result.report["av_offsets"]
    assert a["reliable"] and a["offset_s"] == pytest.approx(TalkingMedia.LAG / 25, abs=0.04)
    assert not b["reliable"] and b["reason"]
    assert result.report["av_shift_frames"] == [TalkingMedia.LAG, 0]
    assert any("speaker b: A/V offset not reliable" in w for w in result.report["warnings"])
    entry = result.entry
    assert entry.av_offsets == [a, b]
    assert {"offset_s", "peak", "frames", "reliable"} <= set(a) and a["frames"] >= 250
    chunk = decode_sample(next(iter_shard_samples(tmp_path / "shards" / entry.shards[0].name)))
    # offsets rest on the whole session, so the index and the report hold them, not each chunk
    assert chunk.meta.av_offsets is None and chunk.meta.av_shift_applied == [TalkingMedia.LAG / 25, 0.0]


def test_inspect_prints_reliable_offsets_and_marks_the_others(tmp_path):
    session = make_session(tmp_path, 8)
    config = BuildConfig(**{**FAST.__dict__, "chunk_s": 20.0})
    result = build_session(session, tmp_path / "shards", config, TalkingMedia(), progress=False)
    assert result.report["av_shift_frames"] == [0, 0]  # found, but not asked to shift
    summary = format_summary([result.entry])
    assert f"A/V offsets a +{TalkingMedia.LAG / 25:.2f} s, b unreliable (best guess" in summary


def test_voice_activity_keeps_listening_stretches_out_of_the_estimate():
    """While listening, an idle face can follow the other talker's cross-talk at another lag;
    given the talker's VA the estimate uses only the talker's own speech."""
    rng = np.random.default_rng(5)
    own, other = speech_like(1500, seed=30), speech_like(1500, seed=31)
    talking = np.zeros(1500, bool)
    talking[:500] = True  # the talker speaks for the first 20 s, then listens
    energy = np.where(talking, own, 0.3 * other)
    activity = np.where(talking, np.roll(own, 4), np.roll(0.3 * other, -20)) + rng.normal(0, 0.05, 1500)
    blind = estimate_av_offset(activity, np.log(energy + 1e-3))
    assert not blind.reliable  # without VA the listening stretches disagree with the speaking ones
    informed = estimate_av_offset(activity, np.log(energy + 1e-3), speaking=talking)
    assert informed.reliable, informed.reason
    assert shift_frames(informed) == 4


def test_one_matching_stretch_is_not_enough():
    """A correlation carried by one 6 s stretch of a 60 s session is flagged, however strong."""
    rng = np.random.default_rng(6)
    energy = speech_like(1500, seed=40)
    activity = rng.normal(0, 1, 1500)
    activity[600:750] = np.roll(energy, 3)[600:750] * 8
    estimate = estimate_av_offset(activity, np.log(energy + 1e-3))
    assert not estimate.reliable and "stretches agree" in estimate.reason
    assert shift_frames(estimate) == 0


def test_a_regular_rhythm_with_two_equal_peaks_is_not_reliable():
    """Syllables every 11 frames make lags 11 frames apart look alike: no offset is a fact."""
    rng = np.random.default_rng(7)
    beat = (np.arange(1500) % 11 < 5).astype(float)
    energy = beat + rng.normal(0, 0.05, 1500)
    activity = np.roll(beat, 2) + rng.normal(0, 0.05, 1500)
    estimate = estimate_av_offset(activity, energy)
    assert not estimate.reliable and estimate.shift_frames == 0


class LateFaceMedia(TalkingMedia):
    """TalkingMedia whose faces appear only after the first 10 s chunk."""

    def faces(self, speaker, n_frames, shift_s):
        frames = super().faces(speaker, n_frames, shift_s)
        for index in range(min(250, len(frames))):
            frames[index] = FakeFace(frames[index].crop, False, None)
        return frames


@pytest.mark.parametrize("av_shift", [False, True])
def test_offsets_rest_on_the_whole_session_not_its_first_chunk(tmp_path, av_shift):
    """No face in the first chunk: the offset is still found from the chunks after it,
    both while the chunks are written and in the first pass that --av-shift needs."""
    session = make_session(tmp_path, 9)
    config = BuildConfig(**{**FAST.__dict__, "chunk_s": 10.0, "av_shift": av_shift})
    result = build_session(session, tmp_path / "shards", config, LateFaceMedia(40.0), progress=False)
    a, _ = result.report["av_offsets"]
    assert a["reliable"], a
    assert a["offset_s"] == pytest.approx(TalkingMedia.LAG / 25, abs=0.04)
    assert a["frames"] > 500  # frames after the first chunk counted
    assert result.report["av_shift_frames"] == ([TalkingMedia.LAG, 0] if av_shift else [0, 0])
