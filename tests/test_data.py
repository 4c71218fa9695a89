"""The window pipeline: window cutting against the chunk layout, swap, shuffling, loader shares."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import (
    SMALL_LAYOUT,
    chunk_of,
    format1_index_record,
    format1_sample,
    session_arrays,
    write_test_shards,
)

from vapdata.constants import SAMPLES_PER_FRAME
from vapdata.index import read_index
from vapdata.shards import ChunkLayout, SessionShardWriter, iter_shard_samples
from vapdata.verify import verify_entry
from vapmodel.data import (
    WindowSpec,
    WindowStream,
    collate_windows,
    count_windows,
    cut_windows,
    make_loader,
    shuffle_buffer,
    slot_quota,
    swap_window,
)

SPF = SAMPLES_PER_FRAME
SMALL_SPEC = WindowSpec(frame_hz=25, context_frames=50, future_frames=50, stride_s=0.5, layout=SMALL_LAYOUT)


def test_windows_cover_every_layout_window_exactly_once() -> None:
    layout = ChunkLayout()  # 60 s chunks, 12 s windows, 0.5 s stride
    spec = WindowSpec(25, 250, 50, 0.5, layout)
    n_frames = 25 * 200 + 7
    starts = []
    for span in layout.chunks(n_frames):
        starts += [span.start_frame + s for s in spec.window_starts(span)]
    assert starts == [layout.window_start_frame(j) for j in range(layout.n_windows(n_frames))]
    assert count_windows(n_frames, spec) == layout.n_windows(n_frames)


def test_shorter_windows_than_the_build_are_cut_once_each() -> None:
    spec = WindowSpec(25, 50, 50, 1.0, ChunkLayout())  # 4 s windows every second
    n_frames = 25 * 130
    starts = [
        span.start_frame + s
        for span in ChunkLayout().chunks(n_frames)
        for s in spec.window_starts(span)
    ]
    assert starts == list(range(0, n_frames - 100 + 1, 25))


def test_window_contents_match_the_session_streams() -> None:
    n_frames = 25 * 20
    arrays = session_arrays(n_frames, 0)
    windows = [w for span in SMALL_LAYOUT.chunks(n_frames) for w in cut_windows(chunk_of(arrays, span), SMALL_SPEC)]
    assert len(windows) == SMALL_LAYOUT.n_windows(n_frames)
    for j, window in enumerate(windows):
        start = SMALL_LAYOUT.window_start_frame(j)
        assert window["start_s"] == pytest.approx(start / 25)
        assert window["audio"].shape == (2, 50 * SPF) and window["faces"].shape == (2, 50, 112, 112)
        assert window["audio"][0, 0] == start and window["audio"][1, -1] == -(start + 49)
        np.testing.assert_array_equal(window["va"], arrays["va"][start : start + 100])
        np.testing.assert_array_equal(window["faces"][:, :, 0, 0], arrays["faces"][:, start : start + 50, 0, 0])


def test_speaker_swap_moves_audio_faces_masks_and_va_together() -> None:
    arrays = session_arrays(25 * 8, 1)
    window = next(cut_windows(chunk_of(arrays, SMALL_LAYOUT.chunks(200)[0]), SMALL_SPEC))
    swapped = swap_window(window)
    np.testing.assert_array_equal(swapped["audio"][0], window["audio"][1])
    np.testing.assert_array_equal(swapped["faces"][1], window["faces"][0])
    np.testing.assert_array_equal(swapped["face_mask"][:, 0], window["face_mask"][:, 1])
    np.testing.assert_array_equal(swapped["va"], window["va"][:, ::-1])
    batch = collate_windows([swapped, window])
    assert torch.equal(batch["va"][0], batch["va"][1].flip(-1))


def test_shuffle_buffer_is_a_seeded_permutation() -> None:
    items = list(range(100))
    a = list(shuffle_buffer(items, 10, random.Random(3)))
    assert sorted(a) == items and a != items
    assert a == list(shuffle_buffer(items, 10, random.Random(3)))
    assert a != list(shuffle_buffer(items, 10, random.Random(4)))


def test_slot_quotas_give_every_rank_the_same_batches() -> None:
    world, workers = 2, 3
    per_rank = [0] * world
    for slot in range(world * workers):
        per_rank[slot // workers] += slot_quota(7, slot, world * workers, world)
    assert per_rank == [7, 7]


def test_stream_reads_every_window_once_and_training_is_seeded(tmp_path: Path) -> None:
    write_test_shards(tmp_path, {"synth/s0": (25 * 14, "en"), "synth/s1": (25 * 11, "fr")})
    urls = sorted(str(p) for p in tmp_path.glob("*.tar"))
    expected = count_windows(25 * 14, SMALL_SPEC) + count_windows(25 * 11, SMALL_SPEC)
    eval_stream = WindowStream(urls, SMALL_SPEC, batch_size=4)
    batches = list(eval_stream)
    assert sum(len(b["session"]) for b in batches) == expected
    starts = [(s, float(t)) for b in batches for s, t in zip(b["session"], b["start_s"])]
    assert len(set(starts)) == expected
    assert {lang for b in batches for lang in b["language"]} == {"en", "fr"}

    def train_order(seed: int, epoch: int) -> list[tuple[str, float]]:
        stream = WindowStream(urls, SMALL_SPEC, 2, batches_per_rank=5, seed=seed, swap_prob=0.5, shuffle_size=8)
        stream.set_epoch(epoch)
        out = list(stream)
        assert len(out) == 5 and all(len(b["session"]) == 2 for b in out)
        return [(s, float(t)) for b in out for s, t in zip(b["session"], b["start_s"])]

    assert train_order(0, 0) == train_order(0, 0)
    assert train_order(0, 0) != train_order(0, 1)


def test_loader_workers_split_shards_and_keep_quota(tmp_path: Path) -> None:
    write_test_shards(tmp_path, {"synth/a": (25 * 9, "en"), "synth/b": (25 * 9, "en")})
    urls = sorted(str(p) for p in tmp_path.glob("*.tar"))
    stream = WindowStream(urls, SMALL_SPEC, 2, batches_per_rank=3, seed=1, shuffle_size=4)
    assert len(list(make_loader(stream, num_workers=2))) == 3
    eval_loader = make_loader(WindowStream(urls, SMALL_SPEC, 3), num_workers=2)
    n = sum(len(b["session"]) for b in eval_loader)
    assert n == 2 * count_windows(25 * 9, SMALL_SPEC)


def test_features_are_computed_in_the_stream(tmp_path: Path) -> None:
    write_test_shards(tmp_path, {"synth/a": (25 * 8, "en")})
    urls = [str(p) for p in tmp_path.glob("*.tar")]

    def energy(audio: torch.Tensor, faces: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"energy": audio.pow(2).mean(-1), "brightness": faces.float().mean((-1, -2))}

    batch = next(iter(WindowStream(urls, SMALL_SPEC, 2, features_fn=energy)))
    assert "audio" not in batch and batch["features"]["energy"].shape == (2, 2)
    assert batch["features"]["brightness"].shape == (2, 2, 50)


def test_format_1_shards_give_the_same_windows_and_verify_clean(tmp_path: Path) -> None:
    (entry,) = write_test_shards(tmp_path / "v2", {"synth/s0": (25 * 14, "en")})
    writer = SessionShardWriter(tmp_path / "v1", "synth-s0")
    for sample in iter_shard_samples(tmp_path / "v2" / entry.shards[0].name):
        writer.write(format1_sample(sample))  # the same chunks as a format-1 build wrote them
    shards = [{"name": s.name, "sha256": s.sha256, "bytes": s.bytes, "samples": s.samples} for s in writer.commit()]
    record = {**format1_index_record(entry.to_dict()), "shards": shards}
    (tmp_path / "v1" / "index.jsonl").write_text(json.dumps(record) + "\n")
    (old,) = read_index(tmp_path / "v1")
    assert old.format_version == 1 and old.face_lookahead == 18 and verify_entry(tmp_path / "v1", old) == []

    def windows(folder: str) -> list[tuple]:
        urls = sorted(str(p) for p in (tmp_path / folder).glob("*.tar"))
        return [(s, float(t), a.sum().item(), v.sum().item()) for b in WindowStream(urls, SMALL_SPEC, batch_size=4)
                for s, t, a, v in zip(b["session"], b["start_s"], b["audio"], b["va"])]

    assert windows("v1") == windows("v2") and len(windows("v1")) == count_windows(25 * 14, SMALL_SPEC)
