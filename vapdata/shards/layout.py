"""Chunk and window geometry of the shard format (docs/shard-format.md): which frames a chunk holds, which
windows it owns.

Every training window (context + future, at a fixed stride) lies inside exactly one chunk,
so a loader reads a chunk and cuts its windows without looking at neighbours. The grid
rule (:meth:`ChunkLayout.windows_in_chunk`) is coded here once; the builder and the
training loader both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

from vapdata.constants import FRAME_HZ, SAMPLE_RATE
from vapdata.errors import ConfigError
from vapdata.records import Record


class LayoutError(ConfigError):
    """A chunk layout whose windows could not be recovered from its chunks (says why)."""


def _exact(value: float) -> Fraction:
    """A decimal number as an exact fraction (0.5 -> 1/2, 0.04 -> 1/25)."""
    return Fraction(str(value))


def samples_per_frame(sample_rate: int = SAMPLE_RATE, frame_hz: int = FRAME_HZ) -> int:
    """Audio samples per video frame; the rates must divide (16 kHz / 25 fps = 640)."""
    if sample_rate % frame_hz:
        raise ValueError(f"sample rate {sample_rate} is not a multiple of frame rate {frame_hz}")
    return sample_rate // frame_hz


@dataclass(frozen=True)
class ChunkSpan:
    """One chunk on the session timeline: frames [start_frame, end_frame)."""

    index: int
    start_frame: int
    end_frame: int
    frame_hz: int = FRAME_HZ

    @property
    def n_frames(self) -> int:
        return self.end_frame - self.start_frame

    @property
    def start_s(self) -> float:
        return self.start_frame / self.frame_hz

    @property
    def end_s(self) -> float:
        return self.end_frame / self.frame_hz


@dataclass(frozen=True)
class ChunkLayout(Record):
    """How a session is cut into chunks so that windows are recoverable.

    Window ``j`` starts at ``j * stride_s`` seconds, i.e. at frame
    ``floor(j * stride_s * frame_hz)``, and spans ``window_frames`` frames. Chunk ``k``
    owns windows ``k*M ... k*M + M - 1`` with ``M = (chunk_s - window_s) / stride_s + 1``
    and starts at the first frame of its first window, so each window lies inside exactly
    one chunk (the one that owns it) and chunks start every ``M * stride_s`` seconds.
    """

    chunk_s: float = 60.0
    window_s: float = 12.0
    stride_s: float = 0.5
    frame_hz: int = FRAME_HZ

    def __post_init__(self) -> None:
        chunk, window, stride = _exact(self.chunk_s), _exact(self.window_s), _exact(self.stride_s)
        for name, value in (("chunk_s", chunk), ("window_s", window)):
            if (value * self.frame_hz).denominator != 1:
                raise LayoutError(f"{name}={float(value)} is not a whole number of frames")
        if stride * self.frame_hz < 1:
            raise LayoutError(f"stride_s={self.stride_s} is shorter than one frame")
        if window <= 0 or chunk < window:
            raise LayoutError(f"need 0 < window_s <= chunk_s, got {self.window_s}, {self.chunk_s}")
        if stride > window:
            raise LayoutError(f"stride_s={self.stride_s} is longer than window_s={self.window_s}: the chunks "
                              "would leave frames between them; choose stride_s <= window_s")  # fmt: skip
        if ((chunk - window) / stride).denominator != 1:
            raise LayoutError(
                f"chunk_s - window_s = {float(chunk - window)} s is not a multiple of "
                f"stride_s = {self.stride_s} s; choose chunk_s = window_s + k * stride_s"
            )

    @property
    def chunk_frames(self) -> int:
        return int(_exact(self.chunk_s) * self.frame_hz)

    @property
    def window_frames(self) -> int:
        return int(_exact(self.window_s) * self.frame_hz)

    @property
    def windows_per_chunk(self) -> int:
        """M: windows owned by each chunk (97 for 60 s / 12 s / 0.5 s)."""
        return int((_exact(self.chunk_s) - _exact(self.window_s)) / _exact(self.stride_s)) + 1

    def window_start_frame(self, window_index: int) -> int:
        """Session frame where window ``window_index`` starts (floor of its start time)."""
        return math.floor(window_index * _exact(self.stride_s) * self.frame_hz)

    def n_windows(self, n_frames: int) -> int:
        """Number of whole layout windows in a session of ``n_frames`` frames: the ``j``
        whose (floored) start frame leaves room for a window, ``floor(j * stride) <= n - W``."""
        if n_frames < self.window_frames:
            return 0
        stride_frames = _exact(self.stride_s) * self.frame_hz
        return math.ceil((n_frames - self.window_frames + 1) / stride_frames)

    def chunks(self, n_frames: int) -> list[ChunkSpan]:
        """The chunks of a session: they own every window and together cover every frame."""
        if n_frames <= 0:
            return []
        spans: list[ChunkSpan] = []
        n_owning = max(1, math.ceil(self.n_windows(n_frames) / self.windows_per_chunk))
        index = 0
        while index < n_owning or spans[-1].end_frame < n_frames:
            start = self.window_start_frame(index * self.windows_per_chunk)
            end = min(start + self.chunk_frames, n_frames)
            spans.append(ChunkSpan(index, start, end, self.frame_hz))
            index += 1
        return spans

    def windows_in_chunk(
        self, chunk: ChunkSpan, window_frames: int | None = None, stride_s: float | None = None
    ) -> list[int]:
        """Chunk-relative start frames of the windows ``chunk`` owns.

        Windows start at session frame ``floor(j * stride_s * frame_hz)`` (the layout's
        own window length and stride unless given: a loader may cut shorter windows or
        use a coarser stride). A chunk owns the windows that start before the next chunk
        does and fit inside it, so every window of a session is owned exactly once.
        """
        length = self.window_frames if window_frames is None else window_frames
        stride = _exact(self.stride_s if stride_s is None else stride_s) * self.frame_hz
        next_chunk = self.window_start_frame((chunk.index + 1) * self.windows_per_chunk)
        j = math.ceil(chunk.start_frame / stride)
        starts = []
        while (start := math.floor(j * stride)) < next_chunk and start + length <= chunk.end_frame:
            starts.append(start - chunk.start_frame)
            j += 1
        return starts
