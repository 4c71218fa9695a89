"""Audio reading: widths, rates, channels, resampling quality, streaming, statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import soundfile as sf

from vapdata.media.audio import AudioReader, iter_audio_blocks, load_audio


def tone(freq: float, rate: int, seconds: float, amplitude: float = 0.5) -> np.ndarray:
    t = np.arange(int(rate * seconds)) / rate
    return (amplitude * np.sin(2 * np.pi * freq * t)).astype(np.float64)


def dominant_hz(x: np.ndarray, rate: int) -> float:
    spectrum = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    return float(np.fft.rfftfreq(len(x), 1 / rate)[spectrum.argmax()])


@pytest.mark.parametrize(
    "rate,subtype",
    [(48000, "PCM_24"), (16000, "PCM_16"), (44100, "PCM_32"), (22050, "FLOAT"), (8000, "PCM_U8")],
)
def test_any_width_and_rate_comes_out_16k_mono_float32(tmp_path, rate, subtype):
    path = tmp_path / "expert.audio.wav"
    sf.write(path, tone(440, rate, 2.0), rate, subtype=subtype)
    samples, stats = load_audio(path)
    assert samples.dtype == np.float32 and samples.ndim == 1
    assert abs(len(samples) - 32000) <= 1
    assert stats.source_rate == rate and stats.subtype == subtype and stats.channels == 1
    assert stats.duration_s == pytest.approx(2.0, abs=1 / rate)
    assert dominant_hz(samples, 16000) == pytest.approx(440, abs=2)
    assert stats.peak_dbfs == pytest.approx(20 * math.log10(0.5), abs=0.1)
    assert stats.rms_dbfs == pytest.approx(20 * math.log10(0.5 / math.sqrt(2)), abs=0.1)


def test_resampler_removes_content_above_the_new_nyquist(tmp_path):
    """A 12 kHz tone at 48 kHz must vanish at 16 kHz, not alias to 4 kHz."""
    path = tmp_path / "a.wav"
    sf.write(path, tone(12000, 48000, 1.0) + tone(1000, 48000, 1.0, 0.1), 48000, subtype="PCM_24")
    samples, _ = load_audio(path)
    spectrum = np.abs(np.fft.rfft(samples[1000:-1000]))
    freqs = np.fft.rfftfreq(len(samples) - 2000, 1 / 16000)
    alias = spectrum[np.abs(freqs - 4000) < 20].max()
    wanted = spectrum[np.abs(freqs - 1000) < 20].max()
    assert alias < wanted * 1e-2


def test_channel_choice_and_mixdown(tmp_path):
    path = tmp_path / "stereo.wav"
    left, right = tone(300, 16000, 1.0, 0.4), tone(300, 16000, 1.0, 0.0)
    sf.write(path, np.stack([left, -left + right], axis=1), 16000, subtype="PCM_16")
    a, _ = load_audio(path, channel=0)
    b, _ = load_audio(path, channel=1)
    mix, _ = load_audio(path)
    assert np.allclose(a, -b, atol=1e-4)
    assert np.abs(mix).max() < 1e-3  # opposite channels cancel in the mixdown
    with pytest.raises(ValueError, match="channel 2"):
        load_audio(path, channel=2)


def test_six_channel_mixdown_is_a_named_warning(tmp_path, caplog):
    path = tmp_path / "surround.wav"
    voice = tone(300, 16000, 0.5, 0.5)
    sf.write(path, np.stack([voice] + [np.zeros_like(voice)] * 5, axis=1), 16000)
    with caplog.at_level("WARNING", logger="vapdata.media.audio"):
        mix, stats = load_audio(path)
    assert np.abs(mix).max() == pytest.approx(0.5 / 6, rel=1e-2)  # mixed, not silence
    assert stats.channels == 6 and len(stats.warnings) == 1
    assert str(path) in stats.warnings[0] and "6 audio channels" in stats.warnings[0]
    assert stats.to_json()["warnings"] == list(stats.warnings)
    assert stats.warnings[0] in caplog.text
    assert load_audio(path, channel=0)[1].warnings == ()  # a chosen channel is no mixdown


def test_streaming_blocks_are_bounded_and_equal_the_whole(tmp_path):
    path = tmp_path / "long.wav"
    sf.write(path, tone(200, 48000, 5.0), 48000, subtype="PCM_24")
    blocks = list(iter_audio_blocks(path, block_s=0.5))
    assert len(blocks) >= 10
    assert max(len(b) for b in blocks) <= 0.5 * 16000 * 1.1
    whole, _ = load_audio(path, block_s=5.0)
    joined = np.concatenate(blocks)
    assert len(joined) == len(whole)
    assert np.allclose(joined, whole, atol=1e-4)


def test_clipping_and_silence_are_reported(tmp_path):
    clipped = tmp_path / "clipped.wav"
    x = np.clip(tone(100, 16000, 1.0, amplitude=2.0), -1, 1)
    sf.write(clipped, x, 16000, subtype="PCM_16")
    _, stats = load_audio(clipped)
    expected = np.mean(np.abs(x) >= 0.999)
    assert stats.clipped_fraction == pytest.approx(expected, abs=0.01) and expected > 0.3
    assert not stats.silent
    silent = tmp_path / "silent.wav"
    sf.write(silent, np.zeros(16000), 16000, subtype="PCM_16")
    _, stats = load_audio(silent)
    assert stats.silent and stats.peak_dbfs == -math.inf and stats.clipped_fraction == 0
    assert stats.to_json()["peak_dbfs"] is None


def test_stats_only_after_reading(tmp_path):
    path = tmp_path / "a.wav"
    sf.write(path, tone(100, 16000, 0.1), 16000)
    reader = AudioReader(path)
    with pytest.raises(RuntimeError):
        _ = reader.stats
    list(reader.blocks())
    assert reader.stats.duration_s == pytest.approx(0.1)
