"""vapdata.shards: chunk layout math, sample codec, reproducible tars, reading."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile

import numpy as np
import pytest
import webdataset as wds
from helpers import boxes_for_mask, format1_sample, sample_meta

from vapdata.constants import CROP_SIZE, SHARD_FORMAT_VERSION
from vapdata.index import IndexEntry, ShardInfo, write_index
from vapdata.shards import (
    Chunk,
    ChunkLayout,
    ChunkSpan,
    SessionShardWriter,
    ShardFormatError,
    decode_faces,
    decode_sample,
    encode_faces,
    encode_sample,
    iter_shard_samples,
    sample_key,
    session_shards,
)

# --- layout ----------------------------------------------------------------------------


@pytest.mark.parametrize("n_frames", [1, 299, 300, 1500, 1501, 1513, 2712, 2713, 7777, 90_000])
def test_every_window_lies_inside_exactly_one_chunk(n_frames):
    layout = ChunkLayout()  # 60 s chunks, 12 s windows, 0.5 s stride, 25 fps
    chunks = layout.chunks(n_frames)
    owner = {c.start_frame + offset: c.index for c in chunks for offset in layout.windows_in_chunk(c)}
    assert len(owner) == layout.n_windows(n_frames)
    step = max(1, layout.n_windows(n_frames) // 500)
    for window in range(0, layout.n_windows(n_frames), step):
        start = layout.window_start_frame(window)
        end = start + layout.window_frames
        inside = [c.index for c in chunks if c.start_frame <= start and end <= c.end_frame]
        assert inside == [owner[start]]
    assert chunks[0].start_frame == 0 and chunks[-1].end_frame == n_frames
    assert all(a.end_frame > b.start_frame for a, b in zip(chunks, chunks[1:]))  # no holes


def test_duplication_stays_below_1_3():
    layout = ChunkLayout()
    worst = max(sum(c.n_frames for c in layout.chunks(n)) / n for n in range(1, 30_000, 11))
    assert worst <= 1.3
    assert sum(c.n_frames for c in layout.chunks(250_000)) / 250_000 == pytest.approx(60 / 48.5, abs=0.01)


def test_windows_in_chunk_lists_each_window_once_with_its_offset():
    layout = ChunkLayout(chunk_s=20, window_s=12, stride_s=0.5)
    n_frames = 2000
    listed = []
    for chunk in layout.chunks(n_frames):
        for offset in layout.windows_in_chunk(chunk):
            assert offset + layout.window_frames <= chunk.n_frames
            listed.append(chunk.start_frame + offset)
    assert listed == [layout.window_start_frame(j) for j in range(layout.n_windows(n_frames))]


def test_windows_in_chunk_with_shorter_windows_and_a_coarser_stride():
    layout = ChunkLayout()  # the loader may cut 4 s windows every second from 12 s-window chunks
    n_frames = 25 * 130
    starts = [c.start_frame + o for c in layout.chunks(n_frames) for o in layout.windows_in_chunk(c, 100, 1.0)]
    assert starts == list(range(0, n_frames - 100 + 1, 25))


def test_chunk_starts_default_hop_and_frame_boundaries():
    starts = [c.start_s for c in ChunkLayout().chunks(200 * 25)]
    assert starts[:3] == [0.0, 48.48, 97.0]  # 97 windows of 0.5 s per chunk, floored to frames
    assert all(abs(s * 25 - round(s * 25)) < 1e-9 for s in starts)


@pytest.mark.parametrize("kwargs", [
    {"chunk_s": 10, "window_s": 12},  # window longer than the chunk
    {"chunk_s": 60.3, "window_s": 12},  # chunk - window not a multiple of the stride
    {"stride_s": 0.01},  # stride shorter than a frame
    {"window_s": 12.01},  # not a whole number of frames
])
def test_invalid_layouts_are_refused(kwargs):
    with pytest.raises(ValueError):
        ChunkLayout(**kwargs)


# --- one sample ------------------------------------------------------------------------


def smooth_faces(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:CROP_SIZE, :CROP_SIZE]
    frames = [120 + 60 * np.sin(x / 9 + t / 5) * np.cos(y / 7) + rng.normal(0, 1, x.shape) for t in range(n)]
    return np.clip(frames, 0, 255).astype(np.uint8)


def make_chunk(n: int = 50, key: str = "noxi-001__c00000") -> Chunk:
    rng = np.random.default_rng(1)
    mask = np.ones((n, 2), bool)
    mask[10:20, 1] = False
    return Chunk(
        key=key,
        audio=(rng.normal(0, 0.1, (2, 640 * n))).astype(np.float32),
        faces=np.stack([smooth_faces(n, 0), smooth_faces(n, 1)]),
        mask=mask,
        va=(rng.random((n, 2)) > 0.5).astype(np.uint8),
        va_segments={"a": [[0.1, 1.0]], "b": []},
        meta=sample_meta(ChunkSpan(0, 0, n), "noxi/001", layout=ChunkLayout()),
        boxes=boxes_for_mask(mask),
    )


def test_sample_round_trip():
    chunk = make_chunk()
    decoded = decode_sample(encode_sample(chunk))
    int16 = decode_sample(encode_sample(chunk), audio_dtype="int16")
    assert int16.audio.dtype == np.int16
    assert np.abs(decoded.audio - chunk.audio).max() <= 1 / 32768 + 1e-7  # 16-bit FLAC
    assert decoded.audio.dtype == np.float32 and decoded.audio.shape == (2, 640 * 50)
    assert (decoded.mask == chunk.mask).all() and decoded.mask.dtype == np.bool_
    assert (decoded.va == chunk.va).all() and decoded.va_segments == chunk.va_segments
    mse = np.mean((decoded.faces.astype(float) - chunk.faces) ** 2)
    assert 10 * np.log10(255**2 / mse) > 35  # PSNR of the H.264 face crops


def test_face_encoding_is_byte_deterministic():
    frames = smooth_faces(60, 3)
    digests = {hashlib.sha256(encode_faces(frames)).hexdigest() for _ in range(4)}
    assert len(digests) == 1
    assert decode_faces(encode_faces(frames)).shape == (60, CROP_SIZE, CROP_SIZE)


def test_inconsistent_or_unknown_samples_are_refused():
    chunk = make_chunk()
    chunk.va = chunk.va[:-1]
    with pytest.raises(ShardFormatError):
        encode_sample(chunk)
    sample = encode_sample(make_chunk())
    version = f'"format_version":{SHARD_FORMAT_VERSION}'.encode()
    sample["meta.json"] = sample["meta.json"].replace(version, b'"format_version":9')
    with pytest.raises(ShardFormatError, match="format_version"):
        decode_sample(sample)
    with pytest.raises(ValueError):
        sample_key("noxi.001", 0)


def test_a_meta_json_without_a_field_is_an_error_naming_the_sample():
    sample = encode_sample(make_chunk())
    meta = json.loads(sample["meta.json"])
    del meta["session_n_frames"]
    sample["meta.json"] = json.dumps(meta).encode()
    with pytest.raises(ShardFormatError, match="noxi-001__c00000.meta.json: missing session_n_frames"):
        decode_sample(sample)
    meta["session_n_frames"] = "50"
    sample["meta.json"] = json.dumps(meta).encode()
    with pytest.raises(ShardFormatError, match="session_n_frames must be an integer"):
        decode_sample(sample)


def test_boxes_round_trip_and_must_match_the_mask():
    chunk = make_chunk()
    decoded = decode_sample(encode_sample(chunk))
    assert decoded.boxes.dtype == np.float32 and decoded.boxes.shape == (50, 2, 4)
    np.testing.assert_array_equal(decoded.boxes, chunk.boxes)  # NaN where no face
    assert np.isnan(decoded.boxes[10:20, 1]).all() and np.isfinite(decoded.boxes[:, 0]).all()
    chunk.boxes[0, 0] = np.nan  # a face without a box
    with pytest.raises(ShardFormatError, match="NaN exactly where mask"):
        encode_sample(chunk)
    chunk.boxes = None
    with pytest.raises(ShardFormatError, match="needs boxes"):
        encode_sample(chunk)
    sample = encode_sample(make_chunk())
    del sample["boxes.npy"]
    with pytest.raises(ShardFormatError, match="boxes.npy"):
        decode_sample(sample)


def test_format_1_samples_are_still_read():
    chunk = make_chunk()
    sample = format1_sample(encode_sample(chunk))  # what a format-1 build wrote
    old = decode_sample(sample)
    assert old.boxes is None and old.meta.format_version == 1
    assert old.meta.crop["preset"] == "head" and old.meta.face_lookahead == 18  # vapdata.shards.format1
    assert old.meta.av_offsets[0]["offset_s"] == 0.0 and not old.meta.av_offsets[0]["reliable"]
    np.testing.assert_array_equal(old.mask, chunk.mask)
    np.testing.assert_array_equal(old.va, chunk.va)
    assert old.faces.shape == chunk.faces.shape


# --- tars ---------------------------------------------------------------------------


def write_shards(directory, samples, max_bytes):
    writer = SessionShardWriter(directory, "noxi-001", max_bytes)
    for sample in samples:
        writer.write(sample)
    return writer


def test_shards_roll_over_by_size_and_are_byte_reproducible(tmp_path):
    samples = [encode_sample(make_chunk(20, sample_key("noxi-001", i))) for i in range(3)]
    size = sum(len(v) for k, v in samples[0].items() if k != "__key__")
    first = write_shards(tmp_path / "a", samples, max_bytes=int(size * 1.8))
    assert not list((tmp_path / "a").glob("*.tar"))  # nothing final before commit
    written = first.commit()
    assert [w.samples for w in written] == [1, 1, 1]
    second = write_shards(tmp_path / "b", samples, max_bytes=int(size * 1.8)).commit()
    assert [w.sha256 for w in written] == [w.sha256 for w in second]
    with tarfile.open(tmp_path / "a" / written[0].name) as tar:
        names = tar.getnames()
        assert names == sorted(names) and all(m.mtime == 0 for m in tar.getmembers())
    assert not list((tmp_path / "a").glob("*.partial"))


def test_abort_removes_temporary_files(tmp_path):
    writer = write_shards(tmp_path, [encode_sample(make_chunk(10))], 1 << 30)
    writer.abort()
    assert not list(tmp_path.iterdir())


def test_webdataset_reads_our_shards(tmp_path):
    samples = [encode_sample(make_chunk(10, sample_key("noxi-001", i))) for i in range(2)]
    (shard,) = write_shards(tmp_path, samples, 1 << 30).commit()
    path = str(tmp_path / shard.name)
    ours = [decode_sample(s).key for s in iter_shard_samples(path)]
    theirs = [decode_sample(s).key for s in wds.WebDataset(path, shardshuffle=False)]
    assert ours == theirs == ["noxi-001__c00000", "noxi-001__c00001"]


def test_truncated_shard_is_reported(tmp_path):
    (shard,) = write_shards(tmp_path, [encode_sample(make_chunk(10))], 1 << 30).commit()
    path = tmp_path / shard.name
    path.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(ShardFormatError):
        for sample in iter_shard_samples(path):
            decode_sample(sample)


def test_session_shards_selects_through_the_index(tmp_path):
    entries = [
        IndexEntry(id=f"noxi/00{i}", corpus="noxi", language="en", duration_s=1.0, n_frames=25,
                   va_source="x", shards=[ShardInfo(f"noxi-00{i}-000000.tar", "0", 1, 1)])
        for i in (1, 2)
    ]
    write_index(tmp_path, entries)
    assert session_shards(tmp_path, ["noxi/002"]) == [str(tmp_path / "noxi-002-000000.tar")]
    with pytest.raises(KeyError, match="noxi/009"):
        session_shards(tmp_path, ["noxi/009"])


def test_npy_members_are_plain_arrays():
    sample = encode_sample(make_chunk(10))
    assert np.load(io.BytesIO(sample["mask.npy"]), allow_pickle=False).shape == (10, 2)
