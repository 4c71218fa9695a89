"""vapdata.build keeps memory bounded by the chunk, not the session (issue 5).

Generated streams count what the per-session pipeline pulls from them: at every encoded
chunk it has read at most one block past that chunk's end, and the peak of traced
(Python and numpy) memory is the same for a one-chunk and a six-chunk session. The
encoder is replaced by a recorder so the tests measure the pipeline's own buffering in
well under a second.
"""

from __future__ import annotations

import tracemalloc

import pytest
from helpers import FakeMedia, make_session

import vapdata.build.session_build as build_module
from vapdata.build import BuildConfig

CONFIG = BuildConfig(chunk_s=8.0, window_s=4.0, stride_s=0.5)
AUDIO_BLOCK = 7000  # FakeMedia's audio block (samples)


class CountedFaces:
    """A face source that counts the frames taken from it."""

    def __init__(self, source, counts: dict, key: str) -> None:
        self.source, self.counts, self.key = source, counts, key
        self.stats = source.stats

    def __iter__(self):
        for face in self.source:
            self.counts[self.key] += 1
            yield face


class CountingMedia(FakeMedia):
    """FakeMedia of ``seconds`` seconds that counts audio samples and face frames pulled."""

    def __init__(self, seconds: float) -> None:
        super().__init__(duration_a=seconds + 0.4, duration_b=seconds + 0.9, video=seconds)
        self.pulled = {"audio_0": 0, "audio_1": 0, "faces_0": 0, "faces_1": 0}

    def audio_blocks(self, speaker):
        blocks, stats = super().audio_blocks(speaker)

        def counted():
            for block in blocks:
                self.pulled[f"audio_{speaker}"] += len(block)
                yield block

        return counted(), stats

    def faces(self, speaker, n_frames, shift_s):
        return CountedFaces(super().faces(speaker, n_frames, shift_s), self.pulled, f"faces_{speaker}")


@pytest.fixture()
def recorded(monkeypatch):
    """Replace the sample encoder by one that records (chunk end frame, pulled counts)."""
    calls = []

    def record(chunk, codec):
        assert not chunk.faces.flags.owndata and not chunk.audio.flags.owndata  # no copies
        calls.append((chunk.start_frame + chunk.n_frames, dict(record.media.pulled)))
        return {"__key__": chunk.key, "meta.json": b"{}"}

    monkeypatch.setattr(build_module, "encode_sample", record)
    return record, calls


def build(tmp_path, recorder, seconds: float, name: str) -> CountingMedia:
    media = CountingMedia(seconds)
    recorder.media = media
    session = make_session(tmp_path / "corpus", len(name))
    build_module.build_session(session, tmp_path / name, CONFIG, media, progress=False)
    return media


def test_streams_are_read_only_up_to_the_chunk_being_encoded(tmp_path, recorded):
    recorder, calls = recorded
    media = build(tmp_path, recorder, 60.0, "long")
    assert len(calls) > 5
    for chunk_end, pulled in calls:
        for speaker in (0, 1):
            assert pulled[f"faces_{speaker}"] <= chunk_end
            assert pulled[f"audio_{speaker}"] <= chunk_end * 640 + AUDIO_BLOCK
    first_end, first_pulled = calls[0]
    assert first_pulled["faces_0"] == first_end < media.pulled["faces_0"] == 60 * 25


def test_peak_memory_does_not_grow_with_the_session_length(tmp_path, recorded):
    recorder, calls = recorded

    def peak(seconds: float, name: str) -> int:
        tracemalloc.start()
        try:
            build(tmp_path, recorder, seconds, name)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    short = peak(8.0, "one")  # one chunk
    n_short = len(calls)
    long = peak(40.0, "many")  # nine chunks
    assert n_short == 1 and len(calls) - n_short == 9
    chunk_bytes = 2 * 200 * 112 * 112  # the face crops of one chunk, the largest stream
    assert long - short < 0.1 * chunk_bytes, (short, long)
