"""Streaming decoding onto the 25 fps timeline (vapdata.media.video)."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from helpers import expected_sources, write_gray_video

from vapdata.media.video import TimelineStream, VideoError, gray_array, probe_video


def write_level_video(path: Path, times_ms: list[int], size: tuple[int, int] = (48, 32)) -> Path:
    """A video whose frame k is filled with level k (its number) and shown at times_ms[k]."""
    width, height = size
    frames = [np.full((height, width), level, np.uint8) for level in range(len(times_ms))]
    return write_gray_video(path, frames, times_ms)


def levels(stream) -> list[int]:
    """Frame levels (source frame numbers) in output order, checking indices are 0, 1, ..."""
    out = []
    for expected_index, (index, frame) in enumerate(stream):
        assert index == expected_index
        assert frame.dtype == np.uint8 and frame.ndim == 2
        out.append(int(frame[0, 0]))
    return out


def test_probe_reads_the_file(tmp_path):
    times = [round(k * 1000 / 30) for k in range(45)]
    info = probe_video(write_level_video(tmp_path / "v.mkv", times))
    assert info.codec == "ffv1"
    assert (info.width, info.height) == (48, 32)
    assert info.fps == pytest.approx(30, rel=0.02)
    assert info.duration_s == pytest.approx(1.5, abs=0.05)
    assert abs(info.n_frames - 45) <= 1


def test_30fps_maps_by_timestamp(tmp_path):
    times = [round(k * 1000 / 30) for k in range(90)]  # 3 s at 30 fps
    stream = TimelineStream(write_level_video(tmp_path / "v30.mkv", times))
    got = levels(stream)
    assert len(got) == 75
    assert got == expected_sources(times, 75)
    stats = stream.stats
    assert (stats.decoded, stats.emitted, stats.dropped, stats.repeated) == (90, 75, 15, 0)


def test_12_5fps_shows_every_frame_twice(tmp_path):
    times = [k * 80 for k in range(25)]  # 2 s at 12.5 fps
    stream = TimelineStream(write_level_video(tmp_path / "v12.mkv", times))
    got = levels(stream)
    assert len(got) == 49  # last frame at 1.92 s -> slot 48
    assert got == expected_sources(times, 49)
    assert got[:6] == [0, 0, 1, 1, 2, 2]
    stats = stream.stats
    assert (stats.decoded, stats.dropped, stats.repeated) == (25, 0, 24)


def test_variable_rate_repeats_gaps_and_drops_surplus(tmp_path):
    # a late start, a burst (several frames in one slot) and a long gap
    times = [100, 120, 130, 150, 160, 400, 440, 480]
    stream = TimelineStream(write_level_video(tmp_path / "vfr.mkv", times), start_s=0)
    got = levels(stream)
    assert len(got) == 13  # last frame at 0.48 s -> slot 12
    assert got == expected_sources(times, 13)
    assert got[:4] == [2, 2, 2, 2]  # frames 0-2 share slot 3; before it: what slot 3 shows
    stats = stream.stats
    assert stats.emitted == stats.decoded - stats.dropped + stats.repeated
    assert stats.dropped == len(times) - len(set(got))
    assert stats.repeated == 13 - len(set(got))


def test_timeline_starts_at_the_file_start_unless_told(tmp_path):
    path = write_level_video(tmp_path / "late.mkv", [200, 240, 280])
    assert probe_video(path).start_s == pytest.approx(0.2)
    assert levels(TimelineStream(path)) == [0, 1, 2]
    assert levels(TimelineStream(path, start_s=0.0)) == [0] * 6 + [1, 2]
    assert levels(TimelineStream(path, start_s=0.24)) == [1, 2]


def test_n_frames_pads_and_stops(tmp_path):
    times = [round(k * 1000 / 30) for k in range(60)]
    path = write_level_video(tmp_path / "v.mkv", times)
    padded = TimelineStream(path, n_frames=60)
    got = levels(padded)
    assert len(got) == 60 and got[50:] == [59] * 10
    assert padded.stats.repeated == 60 - len(set(got))
    short = TimelineStream(path, n_frames=10)
    got = levels(short)
    assert got == expected_sources(times, 10)
    assert short.stats.decoded < 20  # stopped decoding early


def test_decoding_is_lazy(tmp_path):
    times = [k * 40 for k in range(100)]
    stream = TimelineStream(write_level_video(tmp_path / "v.mkv", times))
    iterator = iter(stream)
    index, frame = next(iterator)
    assert index == 0 and int(frame[0, 0]) == 0
    assert stream.stats.decoded < 20
    assert not frame.flags.writeable
    with pytest.raises(RuntimeError, match="only once"):
        iter(stream)


def test_rgb_output(tmp_path):
    path = write_level_video(tmp_path / "v.mkv", [0, 40])
    frames = [frame for _, frame in TimelineStream(path, gray=False)]
    assert frames[0].shape == (32, 48, 3)


def test_unreadable_files_raise_video_error(tmp_path):
    with pytest.raises(VideoError, match="missing.mp4"):
        probe_video(tmp_path / "missing.mp4")
    audio_only = tmp_path / "audio.wav"
    with av.open(str(audio_only), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=16000, layout="mono")
        frame = av.AudioFrame.from_ndarray(
            np.zeros((1, 1600), np.int16), format="s16", layout="mono"
        )
        frame.sample_rate = 16000
        container.mux(stream.encode(frame))
        container.mux(stream.encode())
    with pytest.raises(VideoError, match="no video stream"):
        probe_video(audio_only)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(VideoError, match="junk.mp4"):
        list(TimelineStream(junk))


def test_grid_clip_decodes_on_the_timeline(grid_dir):
    path = sorted(grid_dir.glob("*.mpg"))[0]
    info = probe_video(path)
    assert (info.width, info.height, round(info.fps)) == (360, 288, 25)
    stream = TimelineStream(path)
    count = 0
    for index, frame in stream:
        assert frame.shape == (288, 360)
        count = index + 1
    assert count == stream.stats.decoded == stream.stats.emitted
    assert abs(count - info.n_frames) <= 1
    assert stream.stats.dropped == stream.stats.repeated == 0


@pytest.mark.parametrize("pixel_format", ["yuv420p", "yuvj420p", "nv12", "yuv444p", "rgb24"])
def test_gray_frames_are_the_values_swscale_gives(pixel_format):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (50, 66, 3), dtype=np.uint8)  # odd sizes: padded planes
    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=pixel_format)
    assert (gray_array(frame) == frame.to_ndarray(format="gray")).all()
