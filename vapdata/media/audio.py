"""Audio reading: any PCM/float WAV, mono, resampled to the build rate, streamed in blocks.

NoXi audio is 48 kHz 24-bit, NoXi+J 16 kHz; widths and rates are read from the file,
never assumed. Samples are read with soundfile in blocks and resampled with soxr's
streaming resampler (a proper anti-aliasing filter), so memory is bounded by the block
size, not by the file length. Level statistics (peak, RMS, clipping, silence) are
measured on the source samples while streaming.

Multi-channel files are mixed down to mono (the mean of the channels) unless a channel
is picked; the mixdown is logged and recorded in :attr:`AudioStats.warnings` (the build
copies it into the session's warnings), since channels holding different people would
blend them into one track.

Non-finite samples (NaN, ±inf: only float files hold them, e.g. a damaged export) are
set to 0 (silence) before mixing and resampling, which would smear one NaN over the
filter's length and every later level statistic. The first one is logged as a warning
naming the file and the time; the count is recorded in :attr:`AudioStats.warnings`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from vapdata.constants import SAMPLE_RATE

DEFAULT_BLOCK_S = 10.0
CLIP_LEVEL = 0.999  # |x| at or above this (float full scale 1.0) counts as clipped
SILENT_RMS_DBFS = -60.0  # a channel whose RMS is below this is reported silent
RESAMPLE_QUALITY = "HQ"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AudioStats:
    """What a speaker's audio file is and how loud it is (measured on the source)."""

    source_rate: int
    channels: int
    subtype: str
    duration_s: float
    peak_dbfs: float
    rms_dbfs: float
    clipped_fraction: float
    silent: bool
    warnings: tuple[str, ...] = ()  # what reading changed, e.g. a multi-channel mixdown

    def to_json(self) -> dict:
        """JSON-safe dict (-inf dBFS of digital silence written as None)."""
        out = dict(self.__dict__, warnings=list(self.warnings))
        for key in ("peak_dbfs", "rms_dbfs"):
            out[key] = None if math.isinf(out[key]) else round(out[key], 2)
        return out


def audio_info(path: str | os.PathLike) -> sf._SoundFileInfo:
    """Rate, channels, subtype and frame count of an audio file, without reading samples."""
    return sf.info(os.fspath(path))


class AudioReader:
    """Streams one audio file as mono float32 blocks at ``sample_rate``.

    Iterate :meth:`blocks` once; afterwards :attr:`stats` holds the level statistics.
    ``channel`` picks one source channel; None mixes all channels down to mono.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        sample_rate: int = SAMPLE_RATE,
        block_s: float = DEFAULT_BLOCK_S,
        channel: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.info = audio_info(self.path)
        if channel is not None and not 0 <= channel < self.info.channels:
            raise ValueError(
                f"{self.path}: channel {channel} requested, the file has {self.info.channels}"
            )
        if block_s <= 0:
            raise ValueError(f"block_s must be > 0, got {block_s}")
        self.sample_rate = int(sample_rate)
        self.block_frames = max(1, int(round(block_s * self.info.samplerate)))
        self.channel = channel
        self.warnings = self._mixdown_warnings()
        self._stats: AudioStats | None = None
        self._nonfinite = 0  # samples repaired so far
        self._first_nonfinite_s: float | None = None

    def _mixdown_warnings(self) -> tuple[str, ...]:
        """A warning naming the file and channel count when several channels become one."""
        if self.channel is not None or self.info.channels == 1:
            return ()
        message = (
            f"{self.path}: {self.info.channels} audio channels mixed down to mono; if they "
            "hold different people, give each speaker a file of its own"
        )
        log.warning(message)
        return (message,)

    @property
    def stats(self) -> AudioStats:
        if self._stats is None:
            raise RuntimeError("AudioReader.stats is available after blocks() is exhausted")
        return self._stats

    def blocks(self) -> Iterator[np.ndarray]:
        """Yield mono float32 blocks at the target rate; the last flushes the resampler."""
        meter = _LevelMeter()
        resampler = self._resampler()
        for block in sf.blocks(
            os.fspath(self.path), blocksize=self.block_frames, dtype="float32", always_2d=True
        ):
            picked = block[:, self.channel] if self.channel is not None else block
            source = self._finite(picked, meter.frames)
            meter.add(source)
            mono = np.ascontiguousarray(source if source.ndim == 1 else source.mean(axis=1))
            out = resampler.resample_chunk(mono) if resampler else mono
            if out.size:
                yield out.astype(np.float32, copy=False)
        if resampler is not None:
            tail = resampler.resample_chunk(np.zeros(0, dtype=np.float32), last=True)
            if tail.size:
                yield tail.astype(np.float32, copy=False)
        if self._nonfinite:
            self.warnings += (self._repair_warning(meter.count),)
        self._stats = meter.stats(self.info, self.warnings)

    def _finite(self, source: np.ndarray, offset: int) -> np.ndarray:
        """``source`` with NaN/inf set to 0, counting them; ``offset``: its first frame in the file."""
        clean, bad = repair_nonfinite(source)
        if bad:
            if self._first_nonfinite_s is None:  # logged at once: a reader may stop before the end
                rows_ok = np.isfinite(source).reshape(len(source), -1).all(axis=1)
                self._first_nonfinite_s = (offset + int(np.argmin(rows_ok))) / self.info.samplerate
                log.warning(f"{self._name()}: a sample that is not finite (NaN or inf) at "
                            f"{self._first_nonfinite_s:.3f} s: such samples are set to 0 (silence); "
                            "the file is damaged there")  # fmt: skip
            self._nonfinite += bad
        return clean

    def _repair_warning(self, total: int) -> str:
        """The warning recorded for the non-finite samples set to 0, with their count of ``total`` read."""
        return (
            f"{self._name()}: {self._nonfinite} of {total} samples were not finite (NaN or inf), the "
            f"first at {self._first_nonfinite_s:.3f} s; set to 0 (silence): the file is damaged there"
        )

    def _name(self) -> str:
        return f"{self.path}" if self.channel is None else f"{self.path} (channel {self.channel})"

    def _resampler(self) -> soxr.ResampleStream | None:
        if self.info.samplerate == self.sample_rate:
            return None
        return soxr.ResampleStream(
            self.info.samplerate, self.sample_rate, 1, dtype="float32", quality=RESAMPLE_QUALITY
        )


def repair_nonfinite(samples: np.ndarray) -> tuple[np.ndarray, int]:
    """``samples`` with NaN and ±inf set to 0 (a copy only when there are any), and their number."""
    finite = np.isfinite(samples)
    if finite.all():
        return samples, 0
    bad = int(finite.size - np.count_nonzero(finite))
    return np.where(finite, samples, 0).astype(samples.dtype, copy=False), bad


class _LevelMeter:
    """Running peak, sum of squares and clipped-sample count over streamed blocks."""

    def __init__(self) -> None:
        self.peak = 0.0
        self.sum_squares = 0.0
        self.clipped = 0
        self.count = 0
        self.frames = 0  # source frames seen (a frame: one sample of every channel)

    def add(self, samples: np.ndarray) -> None:
        if not samples.size:
            return
        self.frames += len(samples)
        magnitude = np.abs(samples)
        self.peak = max(self.peak, float(magnitude.max()))
        self.sum_squares += float(np.square(samples, dtype=np.float64).sum())
        self.clipped += int(np.count_nonzero(magnitude >= CLIP_LEVEL))
        self.count += samples.size

    def stats(self, info: sf._SoundFileInfo, warnings: tuple[str, ...] = ()) -> AudioStats:
        rms = math.sqrt(self.sum_squares / self.count) if self.count else 0.0
        rms_dbfs = _dbfs(rms)
        return AudioStats(
            source_rate=int(info.samplerate),
            channels=int(info.channels),
            subtype=str(info.subtype),
            duration_s=info.frames / info.samplerate,
            peak_dbfs=_dbfs(self.peak),
            rms_dbfs=rms_dbfs,
            clipped_fraction=self.clipped / self.count if self.count else 0.0,
            silent=rms_dbfs < SILENT_RMS_DBFS,
            warnings=warnings,
        )


def _dbfs(level: float) -> float:
    return 20.0 * math.log10(level) if level > 0 else -math.inf


def iter_audio_blocks(
    path: str | os.PathLike,
    sample_rate: int = SAMPLE_RATE,
    block_s: float = DEFAULT_BLOCK_S,
    channel: int | None = None,
) -> Iterator[np.ndarray]:
    """Mono float32 blocks of ``path`` at ``sample_rate`` (see :class:`AudioReader`)."""
    return AudioReader(path, sample_rate, block_s, channel).blocks()


def load_audio(
    path: str | os.PathLike,
    sample_rate: int = SAMPLE_RATE,
    channel: int | None = None,
    block_s: float = DEFAULT_BLOCK_S,
) -> tuple[np.ndarray, AudioStats]:
    """Whole file as one mono float32 array at ``sample_rate``, plus its statistics."""
    reader = AudioReader(path, sample_rate, block_s, channel)
    blocks = list(reader.blocks())
    samples = np.concatenate(blocks) if blocks else np.zeros(0, dtype=np.float32)
    return samples, reader.stats
