"""Streaming video decoding onto a fixed-rate timeline (PyAV).

A participant video is decoded frame by frame (never the whole file in memory) and
mapped onto a constant-rate timeline (25 fps by default) that starts at t = 0, using
each frame's presentation timestamp rather than its position in the stream. So 30 fps
and variable-rate input land where they belong in time.

Mapping rule (the one of ffmpeg's ``fps`` filter with nearest rounding): a source frame
with time ``s`` (seconds since the stream start) belongs to output slot
``floor(s * fps + 1/2)``; output frame ``i`` shows the latest source frame whose slot is
``<= i``. Several source frames in one slot: the latest wins and the others are counted
as *dropped*; a slot with no source frame repeats the previous output (counted as
*repeated*); slots before the first occupied slot show that slot's frame (also
*repeated*).
``emitted == decoded - dropped + repeated`` always holds.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from vapdata.errors import InputError


class VideoError(InputError, RuntimeError):
    """A video file cannot be opened or decoded (message says which file and why)."""


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about its first video stream."""

    path: str
    codec: str
    width: int
    height: int
    fps: float  # average frame rate (frames / duration); nominal for variable-rate input
    duration_s: float
    n_frames: int  # the container's frame count, or duration x fps when it has none
    time_base: Fraction
    start_s: float  # the file's start time: the default t = 0 of the timeline


@dataclass
class TimelineStats:
    """Counts of a decoded timeline; final once the stream is exhausted."""

    decoded: int = 0  # source frames decoded
    emitted: int = 0  # timeline frames yielded
    dropped: int = 0  # decoded frames never yielded (several in one slot, or past n_frames)
    repeated: int = 0  # timeline frames that repeat an already yielded source frame

    def to_dict(self) -> dict[str, int]:
        """Plain dict for reports and metadata."""
        return asdict(self)


def _open(path: str | Path) -> av.container.InputContainer:
    """Open a media file with a VideoError naming the file when that fails."""
    try:
        return av.open(str(path))
    except (OSError, av.FFmpegError) as exc:
        raise VideoError(f"cannot open video {path}: {exc}") from exc


def _video_stream(container: av.container.InputContainer, path: str | Path) -> av.VideoStream:
    """The first video stream of the container, or a VideoError when there is none."""
    if not container.streams.video:
        raise VideoError(f"{path} has no video stream")
    return container.streams.video[0]


def _stream_duration_s(stream: av.VideoStream, container: av.container.InputContainer) -> float:
    """Duration of the stream, falling back to the container's duration."""
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if container.duration is not None:
        return container.duration / av.time_base
    return 0.0


def _file_start(container: av.container.InputContainer, stream: av.VideoStream) -> Fraction:
    """Start time of the file in seconds: the container's (earliest stream), as ffmpeg uses.

    Falls back to the video stream's start and then to 0 when the file has none.
    """
    if container.start_time is not None:
        return Fraction(container.start_time, av.time_base)
    if stream.start_time is not None:
        return stream.start_time * stream.time_base
    return Fraction(0)


def probe_video(path: str | Path) -> VideoInfo:
    """Read codec, size, average frame rate, duration and frame count from the file."""
    with _open(path) as container:
        stream = _video_stream(container, path)
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        fps = float(rate) if rate else 0.0
        duration_s = _stream_duration_s(stream, container)
        n_frames = stream.frames or round(duration_s * fps)
        return VideoInfo(
            path=str(path),
            codec=stream.codec_context.name,
            width=stream.codec_context.width,
            height=stream.codec_context.height,
            fps=fps,
            duration_s=duration_s,
            n_frames=int(n_frames),
            time_base=stream.time_base,
            start_s=float(_file_start(container, stream)),
        )


def _as_fraction(fps: float | Fraction) -> Fraction:
    """The timeline rate as an exact fraction (29.97 -> 2997/100), validated."""
    rate = Fraction(fps) if isinstance(fps, Fraction) else Fraction(str(fps))
    if rate <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return rate


class TimelineStream:
    """Iterable of ``(index, frame)`` on a constant-rate timeline; see the module doc.

    Frames are read-only uint8 arrays, (H, W) when ``gray`` else (H, W, 3) RGB; a
    repeated frame is the same array object as its first emission. Iterate once;
    ``stats`` holds the counts (final after exhaustion).

    ``n_frames`` forces the output length: the last frame is repeated to pad, decoding
    stops when enough frames were yielded. Without it, the timeline ends with the slot
    of the last source frame. ``start_s`` is the file time (seconds) that becomes
    t = 0: by default the file's start time (``VideoInfo.start_s``); pass 0 to keep a
    late first frame late, or a shifted value to apply an audio-video offset.
    """

    def __init__(
        self,
        path: str | Path,
        fps: float | Fraction = 25.0,
        n_frames: int | None = None,
        gray: bool = True,
        start_s: float | None = None,
    ) -> None:
        if n_frames is not None and n_frames < 0:
            raise ValueError(f"n_frames must be >= 0, got {n_frames}")
        self.path = Path(path)
        self.fps = _as_fraction(fps)
        self.n_frames = n_frames
        self.gray = gray
        self.start_s = None if start_s is None else Fraction(str(start_s))
        self.stats = TimelineStats()
        self._started = False

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self._started:
            raise RuntimeError("a TimelineStream can be iterated only once; create a new one")
        self._started = True
        return self._generate()

    def _decoded_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(slot, array)`` per decoded source frame, in presentation order."""
        with _open(self.path) as container:
            stream = _video_stream(container, self.path)
            stream.thread_type = "AUTO"
            time_base = stream.time_base
            origin = _file_start(container, stream) if self.start_s is None else self.start_s
            step = 1 / (stream.average_rate or stream.guessed_rate or self.fps)
            last_time: Fraction | None = None
            try:
                for frame in container.decode(stream):
                    pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
                    if pts is None:  # no timestamp at all: assume the nominal spacing
                        time = Fraction(0) if last_time is None else last_time + step
                    else:
                        time = pts * time_base - origin
                    last_time = time
                    self.stats.decoded += 1
                    array = gray_array(frame) if self.gray else frame.to_ndarray(format="rgb24")
                    array.flags.writeable = False
                    yield math.floor(time * self.fps + Fraction(1, 2)), array
            except av.FFmpegError as exc:
                raise VideoError(f"decoding {self.path} failed: {exc}") from exc

    def _generate(self) -> Iterator[tuple[int, np.ndarray]]:
        """Hold the latest frame of the current slot; emit it once a later slot starts."""
        limit = self.n_frames
        next_index = 0
        held: np.ndarray | None = None
        held_slot = 0
        frames = self._decoded_frames()
        try:
            for slot, array in frames:
                if held is not None:
                    if slot <= held_slot:  # same slot (or a timestamp going back): latest wins
                        self.stats.dropped += 1
                        held = array
                        continue
                    stop = slot if limit is None else min(slot, limit)
                    yield from self._emit(held, next_index, stop)
                    next_index = max(next_index, stop)
                    if limit is not None and next_index >= limit:
                        self.stats.dropped += 1  # this frame lies past the forced end
                        held = None
                        break
                held, held_slot = array, slot
        finally:
            frames.close()
        if self.stats.decoded == 0:
            raise VideoError(f"{self.path} contains no decodable video frame")
        if held is not None:
            stop = max(held_slot + 1, next_index + 1) if limit is None else limit
            yield from self._emit(held, next_index, stop)

    def _emit(self, array: np.ndarray, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``array`` at indices ``start .. stop-1``; all but the first are repeats.

        An empty range means the frame was superseded before its slot came: dropped.
        """
        if stop <= start:
            self.stats.dropped += 1
            return
        for index in range(start, stop):
            if index > start:
                self.stats.repeated += 1
            self.stats.emitted += 1
            yield index, array


# studio ("limited", MPEG) range luma 16..235 -> full range 0..255, rounded and clipped:
# exactly what FFmpeg's swscale computes for a yuv -> gray conversion (checked on all values)
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * 255 / 219), 0, 255).astype(np.uint8)
_FULL_RANGE_FORMATS = {"gray", "yuvj420p", "yuvj422p", "yuvj444p", "yuvj440p", "yuvj411p"}
_LIMITED_RANGE_FORMATS = {"yuv420p", "yuv422p", "yuv444p", "yuv440p", "yuv411p", "yuv410p",
                          "nv12", "nv21", "nv16", "nv24"}


def gray_array(frame: av.VideoFrame) -> np.ndarray:
    """Full-range gray (H, W) uint8 of a decoded frame, the values of ``to_ndarray("gray")``.

    For 8-bit YUV frames this reads the luma plane as it is (full range) or through a
    lookup table (studio range), which at 1080p costs a fraction of a swscale pass;
    other pixel formats go through swscale.
    """
    name = frame.format.name
    full = name in _FULL_RANGE_FORMATS or (
        name in _LIMITED_RANGE_FORMATS and frame.color_range == 2  # AVCOL_RANGE_JPEG
    )
    if not full and name not in _LIMITED_RANGE_FORMATS:
        return frame.to_ndarray(format="gray")
    plane = frame.planes[0]
    rows = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[: frame.height]
    luma = rows[:, : frame.width]
    return luma.copy() if full else cv2.LUT(luma, _LIMITED_TO_FULL)
