"""Speech-like audio for a synthetic conversation: one close-talk channel per speaker.

Each syllable is a glottal pulse train (pitch contour: declination over the IPU plus a
per-syllable accent) shaped in the frequency domain by a spectral tilt and the three
formants of its vowel, optionally led by a short noise burst (a consonant), under a
smooth attack/release envelope. Breaths are quiet band-passed noise. A channel is its
speaker's speech and breaths, the partner's speech at a low cross-talk level, and room
noise. Speech is synthesised at 16 kHz (what VADs and models read) and resampled to the
output rate; the room noise is full band.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import soxr

from vapdata.constants import SAMPLE_RATE
from vapdata.synth.conversation import Conversation, Syllable, Utterance

# F1, F2, F3 (Hz) of a, e, i, o, u, schwa for an adult male voice; scaled per speaker.
VOWEL_FORMANTS = np.array(
    [
        [730, 1090, 2440],
        [530, 1840, 2480],
        [300, 2250, 3000],
        [570, 840, 2410],
        [320, 870, 2240],
        [500, 1500, 2500],
    ],
    dtype=np.float64,
)
FORMANT_BANDWIDTHS = np.array([90.0, 110.0, 170.0])
FORMANT_GAINS = np.array([1.0, 0.6, 0.3])
# How far the mouth opens on each vowel (used by the face renderer).
VOWEL_OPENNESS = np.array([1.0, 0.65, 0.35, 0.75, 0.4, 0.55])


@dataclass(frozen=True)
class Voice:
    """One speaker's voice: mean pitch, formant scale (vocal tract length), level."""

    f0_hz: float
    formant_scale: float
    level_dbfs: float  # RMS of the speech while active


@dataclass(frozen=True)
class Room:
    """The recording: cross-talk from the partner's microphone and the noise floor."""

    crosstalk_db: float = -44.0  # partner's speech relative to own speech level (a little)
    noise_dbfs: float = -64.0  # RMS of the room noise
    breath_db: float = -24.0  # breath RMS relative to own speech level


def draw_voice(rng: np.random.Generator, low_pitched: bool) -> Voice:
    """A random voice; low-pitched voices get longer vocal tracts (lower formants)."""
    if low_pitched:
        return Voice(rng.uniform(95, 135), rng.uniform(0.95, 1.02), rng.uniform(-24, -20))
    return Voice(rng.uniform(175, 235), rng.uniform(1.1, 1.2), rng.uniform(-24, -20))


def _envelope(n: int, attack: int, release: int) -> np.ndarray:
    """Raised-cosine attack and release around a flat top, ``n`` samples long."""
    env = np.ones(n)
    attack, release = min(attack, n // 2), min(release, n // 2)
    env[:attack] = 0.5 - 0.5 * np.cos(np.pi * np.arange(attack) / max(attack, 1))
    env[n - release :] = 0.5 + 0.5 * np.cos(np.pi * np.arange(release) / max(release, 1))
    return env


def _formant_response(freqs: np.ndarray, formants: np.ndarray, f0: float) -> np.ndarray:
    """Magnitude response: glottal tilt times a parallel bank of formant resonances."""
    tilt = 1.0 / (1.0 + (freqs / (2.0 * f0)) ** 2)
    resonances = FORMANT_GAINS / (
        1.0 + ((freqs[:, None] - formants[None, :]) / (FORMANT_BANDWIDTHS / 2.0)) ** 2
    )
    return tilt * resonances.sum(axis=1)


def _pulse_train(f0: np.ndarray, phase0: float) -> np.ndarray:
    """Unit impulses at every glottal period of the pitch track ``f0`` (Hz per sample)."""
    phase = phase0 + np.cumsum(f0 / SAMPLE_RATE)
    pulses = np.zeros_like(phase)
    pulses[1:][np.diff(np.floor(phase)) > 0] = 1.0
    return pulses


def _syllable_wave(
    syl: Syllable, f0: np.ndarray, voice: Voice, rng: np.random.Generator
) -> np.ndarray:
    """One syllable at SAMPLE_RATE: optional consonant burst, then a filtered vowel."""
    n = len(f0)
    freqs = np.fft.rfftfreq(n, 1.0 / SAMPLE_RATE)
    source = _pulse_train(f0, rng.random()) + 0.02 * rng.standard_normal(n)  # + aspiration
    formants = VOWEL_FORMANTS[syl.vowel] * voice.formant_scale
    vowel = np.fft.irfft(np.fft.rfft(source) * _formant_response(freqs, formants, f0.mean()), n)
    burst_len = int(rng.uniform(0.025, 0.05) * SAMPLE_RATE) if syl.consonant else 0
    wave = vowel * _envelope(n, int(0.015 * SAMPLE_RATE), int(0.03 * SAMPLE_RATE))
    if burst_len:
        wave[:burst_len] *= 0.2
        hiss = np.fft.rfft(rng.standard_normal(n))
        hiss *= np.exp(-(((freqs - rng.uniform(3000, 5500)) / 1200.0) ** 2))
        burst = np.fft.irfft(hiss, n)[:burst_len] * _envelope(burst_len, 40, 80)
        wave[:burst_len] += burst * (np.abs(vowel).max() / (np.abs(burst).max() + 1e-9)) * 0.35
    return wave


def _pitch_track(utterance: Utterance, voice: Voice, start: int, n: int) -> np.ndarray:
    """Per-sample f0 over an utterance: linear declination times smoothed syllable accents."""
    t = (start + np.arange(n)) / SAMPLE_RATE
    progress = (t - utterance.start) / max(utterance.end - utterance.start, 1e-3)
    centres = [(s.start + s.end) / 2 for s in utterance.syllables]
    accents = np.interp(t, centres, [s.pitch for s in utterance.syllables])
    return voice.f0_hz * (1.08 - 0.16 * progress) * accents


def render_speech(
    conv: Conversation, speaker: int, voice: Voice, rng: np.random.Generator
) -> np.ndarray:
    """Clean speech of one speaker over the whole session at SAMPLE_RATE, float64."""
    out = np.zeros(int(np.ceil(conv.duration * SAMPLE_RATE)) + 1)
    for utterance in conv.speech_of(speaker):
        for syl in utterance.syllables:
            start = int(round(syl.start * SAMPLE_RATE))
            n = max(int(round(syl.end * SAMPLE_RATE)) - start, 16)
            f0 = _pitch_track(utterance, voice, start, n)
            out[start : start + n] += _syllable_wave(syl, f0, voice, rng)[: len(out) - start]
    return _scale_active(out, voice.level_dbfs)


def _scale_active(signal: np.ndarray, level_dbfs: float) -> np.ndarray:
    """Scale so the RMS over the active (non-zero) samples is ``level_dbfs``."""
    active = signal[np.abs(signal) > 1e-6]
    if active.size == 0:
        return signal
    rms = float(np.sqrt(np.mean(active**2)))
    return signal * (10 ** (level_dbfs / 20.0) / rms)


def render_breaths(
    conv: Conversation, speaker: int, level_dbfs: float, rng: np.random.Generator
) -> np.ndarray:
    """Breath noise (band 300-2500 Hz, rising then falling) of one speaker at SAMPLE_RATE."""
    out = np.zeros(int(np.ceil(conv.duration * SAMPLE_RATE)) + 1)
    for breath in (b for b in conv.breaths if b.speaker == speaker):
        start = int(breath.start * SAMPLE_RATE)
        n = int((breath.end - breath.start) * SAMPLE_RATE)
        spectrum = np.fft.rfft(rng.standard_normal(n))
        freqs = np.fft.rfftfreq(n, 1.0 / SAMPLE_RATE)
        spectrum[(freqs < 300) | (freqs > 2500)] = 0
        noise = np.fft.irfft(spectrum, n) * np.hanning(n)
        rms = np.sqrt(np.mean(noise**2)) + 1e-12
        out[start : start + n] += noise * (10 ** (level_dbfs / 20.0) / rms)
    return out


def room_noise(n: int, sample_rate: int, level_dbfs: float, rng: np.random.Generator) -> np.ndarray:
    """Room noise of ``n`` samples with RMS ``level_dbfs``: low rumble (< 1 kHz) plus hiss."""
    rumble_rate = 2_000
    rumble = rng.standard_normal(n * rumble_rate // sample_rate + 16)
    rumble = soxr.resample(rumble, rumble_rate, sample_rate)[:n]
    noise = np.pad(rumble, (0, n - len(rumble))) + 0.3 * rng.standard_normal(n)
    return noise * (10 ** (level_dbfs / 20.0) / (np.sqrt(np.mean(noise**2)) + 1e-12))


def render_channels(
    conv: Conversation,
    voices: tuple[Voice, Voice],
    rng: np.random.Generator,
    sample_rate: int = 48_000,
    room: Room | None = None,
) -> np.ndarray:
    """Both microphone channels, ``(samples, 2)`` float32 at ``sample_rate``, in [-1, 1]."""
    room = room or Room()
    speech = [render_speech(conv, s, voices[s], rng) for s in (0, 1)]
    breaths = [render_breaths(conv, s, voices[s].level_dbfs + room.breath_db, rng) for s in (0, 1)]
    crosstalk = 10 ** (room.crosstalk_db / 20.0)
    n_out = int(round(conv.duration * sample_rate))
    channels = []
    for s in (0, 1):
        close = speech[s] + breaths[s] + crosstalk * speech[1 - s]
        if sample_rate != SAMPLE_RATE:
            close = soxr.resample(close, SAMPLE_RATE, sample_rate)
        close = np.pad(close, (0, max(0, n_out - len(close))))[:n_out]
        channels.append(close + room_noise(n_out, sample_rate, room.noise_dbfs, rng))
    return np.clip(np.stack(channels, axis=1), -1.0, 1.0).astype(np.float32)
