"""Training windows from vapdata shards: a WebDataset pipeline of small stages.

    shards of one split/fold (splits.json, corpus/language selection)
      -> shard order (seeded, per epoch) -> this rank's and worker's share
      -> tar samples (webdataset) -> chunks (vapdata.shards.decode_sample)
      -> windows: 10 s context + 2 s future VA, every 0.5 s of the chunk
      -> seeded shuffle buffer -> speaker swap (audio, faces, masks, VA together)
      -> batches -> backbone input features (MFCC / log-mel, computed in the worker)

With a feature cache (vapmodel.cache) the chunks come from the cache shards and carry the
frozen frontend's outputs instead of faces; raw windows carry the frontend's lead-in
frames (vapmodel.frontend), so both give every frame the same frontend output.

Every rank gets the same number of batches per epoch (DDP needs it): each
(rank, worker) slot cycles through its shards until it has produced its quota, which
comes from the window count of the whole split. Evaluation streams go through every
window once, in order, without augmentation.
"""

from __future__ import annotations

import hashlib
import itertools
import random
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import webdataset as wds
from torch import Tensor
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from vapdata.constants import SAMPLES_PER_FRAME
from vapdata.shards import ChunkLayout, ChunkSpan, decode_sample, iter_indexed_samples
from vapdata.shards.tario import ShardListing
from vapmodel.config import DataConfig

FeatureFn = Callable[[Tensor, Tensor], dict[str, Tensor]]


@dataclass(frozen=True)
class WindowSpec:
    """Window geometry in frames (model input = context, label look-ahead = future).

    Which chunk owns a window (so that no window is read twice) is decided by the layout
    the chunk was built with: :func:`cut_windows` takes each chunk's ``meta.layout``;
    ``layout`` serves callers that pass none (a plan of windows for a layout of their own)."""

    frame_hz: int = 25
    context_frames: int = 250
    future_frames: int = 50
    stride_s: float = 0.5
    layout: ChunkLayout = ChunkLayout()
    lead_frames: int = 0  # frames before each window for the backbone's frontend (vapmodel.frontend)

    @classmethod
    def from_config(cls, config: DataConfig) -> WindowSpec:
        hz = config.frame_hz
        return cls(
            hz,
            int(round(config.context_s * hz)),
            int(round(config.future_s * hz)),
            config.stride_s,
            ChunkLayout(frame_hz=hz),
        )

    @property
    def window_frames(self) -> int:
        return self.context_frames + self.future_frames

    def window_starts(self, chunk: ChunkSpan, layout: ChunkLayout | None = None) -> list[int]:
        """Chunk-relative start frames of the windows ``chunk`` owns (the grid rule of
        ``layout``, the chunk's own; ``self.layout`` when not given)."""
        return (layout or self.layout).windows_in_chunk(chunk, self.window_frames, self.stride_s)


def count_windows(n_frames: int, spec: WindowSpec, layout: ChunkLayout | None = None) -> int:
    """Windows of a session of ``n_frames`` built with ``layout`` (default
    ``spec.layout``), as the loader cuts them from its chunks."""
    layout = layout or spec.layout
    return sum(len(spec.window_starts(chunk, layout)) for chunk in layout.chunks(n_frames))


def audio_channels_first(audio: np.ndarray) -> np.ndarray:
    """Chunk audio as (2, samples) float32, whichever way round it was stored."""
    audio = np.asarray(audio)
    if audio.ndim != 2 or 2 not in audio.shape:
        raise ValueError(f"expected stereo audio, got shape {audio.shape}")
    if audio.shape[0] != 2:
        audio = audio.T
    if audio.dtype.kind == "i":
        audio = audio.astype(np.float32) / 32768.0
    return np.ascontiguousarray(audio, dtype=np.float32)


def cut_windows(chunk: Any, spec: WindowSpec) -> Iterator[dict[str, Any]]:
    """Windows of one decoded chunk: inputs over the context, VA over context + future.

    A chunk of the feature cache (``chunk.frontend``, see vapmodel.cache) gives the cached
    frontend outputs of the window instead of its faces; a raw chunk gives the faces, and
    with ``spec.lead_frames`` the faces of the frames before the window (see :func:`lead_in`).
    """
    audio = audio_channels_first(chunk.audio)
    mask = np.asarray(chunk.mask, dtype=bool)  # (F, 2)
    va = np.asarray(chunk.va, dtype=np.float32)  # (F, 2)
    meta = chunk.meta
    cached = getattr(chunk, "frontend", None)
    faces = None if cached is not None else np.asarray(chunk.faces)  # (2, F, 112, 112) uint8
    first = meta.start_frame
    span = ChunkSpan(meta.chunk_index, first, first + len(va), spec.frame_hz)
    for start in spec.window_starts(span, meta.layout):
        end = start + spec.context_frames
        if cached is not None:
            inputs = {"frontend": {name: value[:, start:end] for name, value in cached.items()}}
        else:
            inputs = {"faces": faces[:, start:end], **lead_in(faces, start, spec.lead_frames)}
        yield {
            "audio": audio[:, start * SAMPLES_PER_FRAME : end * SAMPLES_PER_FRAME],
            **inputs,
            "face_mask": mask[start:end],
            "va": va[start : start + spec.window_frames],
            "session": meta.session,
            "language": meta.language,
            "start_s": (first + start) / spec.frame_hz,
        }


def lead_in(faces: np.ndarray, start: int, frames: int) -> dict[str, Any]:
    """The ``frames`` face frames before ``start`` (zeros before the chunk start) and how many are real."""
    if not frames:
        return {}
    real = min(frames, start)
    lead = np.zeros((faces.shape[0], frames, *faces.shape[2:]), faces.dtype)
    lead[:, frames - real :] = faces[:, start - real : start]
    return {"lead_faces": lead, "lead": real}


def swap_window(window: dict[str, Any]) -> dict[str, Any]:
    """The window with speakers A and B exchanged in audio, faces (or cached frontend
    outputs), face masks and VA together."""
    swapped = dict(window)
    swapped["audio"] = window["audio"][::-1]
    for key in ("faces", "lead_faces"):
        if key in window:
            swapped[key] = window[key][::-1]
    if "frontend" in window:
        swapped["frontend"] = {name: value[::-1] for name, value in window["frontend"].items()}
    swapped["face_mask"] = window["face_mask"][:, ::-1]
    swapped["va"] = window["va"][:, ::-1]
    return swapped


def shuffle_buffer(items: Iterable[Any], size: int, rng: random.Random) -> Iterator[Any]:
    """Seeded reservoir-style shuffle with a bounded buffer (webdataset's idea, our own RNG)."""
    buffer: list[Any] = []
    for item in items:
        if len(buffer) < size:
            buffer.append(item)
            continue
        i = rng.randrange(len(buffer))
        buffer[i], item = item, buffer[i]
        yield item
    rng.shuffle(buffer)
    yield from buffer


def collate_windows(windows: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack windows into tensors: audio (B, 2, S), faces (B, 2, T, H, W), va (B, T + future, 2)."""
    def stack(arrays: list[np.ndarray]) -> Tensor:
        return torch.from_numpy(np.stack([np.ascontiguousarray(a) for a in arrays]))

    first = windows[0]
    inputs = {key: stack([w[key] for w in windows]) for key in ("faces", "lead_faces") if key in first}
    if "lead" in first:
        inputs["lead"] = torch.tensor([w["lead"] for w in windows])
    if "frontend" in first:
        inputs["frontend"] = {name: stack([w["frontend"][name] for w in windows]) for name in first["frontend"]}
    return {
        "audio": stack([w["audio"] for w in windows]),
        **inputs,
        "face_mask": stack([w["face_mask"] for w in windows]),
        "va": stack([w["va"] for w in windows]),
        "session": [w["session"] for w in windows],
        "language": [w["language"] for w in windows],
        "start_s": torch.tensor([w["start_s"] for w in windows]),
    }


MODEL_INPUTS = ("audio", "faces", "lead_faces", "lead", "frontend")  # what a feature function reads


def add_features(batch: dict[str, Any], features_fn: FeatureFn | None) -> dict[str, Any]:
    """Replace the raw inputs by backbone input features (kept raw when no function).

    The function gets ``audio`` and ``faces`` (None for cached windows) and, when the
    batch has them, the lead-in faces or the cached frontend outputs as keywords
    (see vapmodel.frontend.WindowFeatures).
    """
    if features_fn is None:
        return batch
    extras = {key: batch[key] for key in MODEL_INPUTS[2:] if key in batch}
    with torch.no_grad():
        features = features_fn(batch["audio"], batch.get("faces"), **extras)
    rest = {k: v for k, v in batch.items() if k not in MODEL_INPUTS}
    return {**rest, "features": features}


SampleDecoder = Callable[[dict], Any]


def decode_chunks(
    urls: Iterable[str], decode: SampleDecoder = decode_sample, listing: ShardListing | None = None
) -> Iterator[Any]:
    """Decoded chunks of the tar shards ``urls``, in order (vapdata.shards.Chunk by default;
    the feature cache passes its own decoder and the ``listing`` of its shards)."""
    for sample in iter_indexed_samples(urls, listing=listing):  # sizes and sample counts checked
        yield decode(sample)


def worker_slot(split_ranks: bool = True) -> tuple[int, int]:
    """(this process's slot, number of slots) over DDP ranks × loader workers (or workers only)."""
    rank, world, _, _ = wds.utils.pytorch_worker_info() if split_ranks else (0, 1, 0, 1)
    info = get_worker_info()
    worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
    return rank * workers + worker, world * workers


def slot_quota(n_batches: int, slot: int, n_slots: int, world: int) -> int:
    """Batches this slot yields so that every rank yields exactly ``n_batches``.

    The loader takes a rank's batches from its workers in turn, so batch i of the rank comes
    from worker i % workers: this is how many of the first ``n_batches`` are the slot's.
    """
    workers = n_slots // world
    worker = slot % workers
    return n_batches // workers + (1 if worker < n_batches % workers else 0)


def resumed_slot(slot: int, n_slots: int, world: int, skip: int) -> int:
    """The slot whose batches this worker yields when a pass starts after ``skip`` batches.

    The loader asks worker 0 first, so the worker that would have given batch ``skip``
    (worker ``skip % workers``) must be the one answering first: worker w plays slot
    w + skip (mod workers) on its rank, and the batches come in the uninterrupted order.
    """
    workers = n_slots // world
    rank, worker = divmod(slot, workers)
    return rank * workers + (worker + skip) % workers


def seed_worker_pass(seed: int, epoch: int, slot: int) -> None:
    """Seed a loader worker's python, numpy and torch generators from (seed, epoch, slot).

    Each pass of a worker then starts from the same random state whether the worker lived
    through earlier epochs or was started by a resumed run (vapmodel.resume).
    """
    value = int.from_bytes(hashlib.sha256(f"{seed}-{epoch}-{slot}-worker".encode()).digest()[:4], "little")
    random.seed(value)
    np.random.seed(value)
    torch.manual_seed(value)


class WindowStream(IterableDataset):
    """Batches of windows from a list of shards (see the module docstring for the stages).

    ``batches_per_rank`` set (training): shuffled, augmented, every rank yields exactly
    that many batches per epoch, cycling through its shards. ``None`` (validation,
    evaluation): every window once, in order, the last batch may be short; with
    ``split_ranks=False`` every DDP rank reads all of it (validation: same numbers on
    every rank, no rank left without batches).
    """

    def __init__(
        self,
        urls: list[str],
        spec: WindowSpec,
        batch_size: int,
        features_fn: FeatureFn | None = None,
        batches_per_rank: int | None = None,
        seed: int = 0,
        swap_prob: float = 0.0,
        shuffle_size: int = 0,
        split_ranks: bool = True,
        decode: SampleDecoder = decode_sample,
        listing: ShardListing | None = None,
    ) -> None:
        super().__init__()
        if not urls:
            raise ValueError("no shards to read")
        self.decode = decode
        self.listing = listing  # the shard records to check against (None: each directory's index)
        self.urls = sorted(urls)
        self.spec = spec
        self.batch_size = batch_size
        self.features_fn = features_fn
        self.batches_per_rank = batches_per_rank
        self.seed = seed
        self.swap_prob = swap_prob
        self.shuffle_size = shuffle_size
        self.split_ranks = split_ranks
        self.epoch = 0
        self.skip = 0  # batches of the first pass after set_epoch already trained on (a resumed run)
        self._passes = 0  # passes since set_epoch: persistent workers never see set_epoch again

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """The next pass is ``epoch``, without its first ``skip`` batches (later passes: whole epochs)."""
        self.epoch = epoch
        self.skip = skip
        self._passes = 0

    def __len__(self) -> int:
        """Batches per epoch on this rank (training streams only; evaluation streams are unsized)."""
        if not self.training:
            raise TypeError("an evaluation stream has no length until it is read")
        return self.batches_per_rank

    @property
    def training(self) -> bool:
        return self.batches_per_rank is not None

    def __iter__(self) -> Iterator[dict[str, Any]]:
        epoch, skip = self.epoch + self._passes, self.skip if self._passes == 0 else 0
        self._passes += 1
        slot, n_slots = worker_slot(self.split_ranks or self.training)
        if not self.training:
            yield from self._batches(self._eval_windows(slot, n_slots))
            return
        _, world, _, _ = wds.utils.pytorch_worker_info()
        slot = resumed_slot(slot, n_slots, world, skip)
        if get_worker_info() is not None:
            seed_worker_pass(self.seed, epoch, slot)
        quota = slot_quota(self.batches_per_rank, slot, n_slots, world)
        done = slot_quota(skip, slot, n_slots, world)  # what the interrupted run took from this slot
        yield from self._batches(self._training_windows(epoch, slot, n_slots), done, quota)

    def _batches(self, windows: Iterable[dict[str, Any]], start: int = 0, stop: int | None = None) -> Iterator[dict[str, Any]]:
        """Batches ``start:stop`` of the windows with their features (skipped ones get none computed)."""
        batches = wds.batched(self.batch_size, collation_fn=collate_windows, partial=not self.training)(windows)
        for batch in itertools.islice(batches, start, stop):
            yield add_features(batch, self.features_fn)

    def _eval_windows(self, slot: int, n_slots: int) -> Iterator[dict[str, Any]]:
        for chunk in decode_chunks(self.urls[slot::n_slots], self.decode, self.listing):
            yield from cut_windows(chunk, self.spec)

    def _training_windows(self, epoch: int, slot: int, n_slots: int) -> Iterator[dict[str, Any]]:
        rng = random.Random(f"{self.seed}-{epoch}-{slot}")
        windows = (
            swap_window(w) if rng.random() < self.swap_prob else w
            for w in self._cycled_windows(epoch, slot, n_slots)
        )
        return shuffle_buffer(windows, self.shuffle_size, rng) if self.shuffle_size > 1 else windows

    def _cycled_windows(self, epoch: int, slot: int, n_slots: int) -> Iterator[dict[str, Any]]:
        """Windows of this slot's shards, reshuffled on every pass, forever (the quota ends the epoch)."""
        order = list(self.urls)
        random.Random(f"{self.seed}-{epoch}").shuffle(order)  # same order on every rank
        mine = order[slot::n_slots] or [order[slot % len(order)]]
        rng = random.Random(f"{self.seed}-{epoch}-{slot}-shards")
        while True:
            produced = 0
            for chunk in decode_chunks(mine, self.decode, self.listing):
                for window in cut_windows(chunk, self.spec):
                    produced += 1
                    yield window
            if not produced:
                raise ValueError(f"shards {mine} hold no chunk long enough for one window")
            rng.shuffle(mine)


PositionFn = Callable[[], tuple[int, int]]  # (epoch, batches of it already done)


class EpochDataLoader(DataLoader):
    """DataLoader that tells its :class:`WindowStream` where to start before workers start.

    Lightning sets epochs on samplers only; an iterable dataset needs it before
    ``iter()`` copies it into the worker processes. ``position_fn`` gives the epoch and
    the batches of it already trained on (from the trainer's step count, so a resumed run
    continues the same batches); by default, a count of passes from batch 0.
    """

    def __init__(self, dataset: WindowStream, position_fn: PositionFn | None = None, **kwargs: Any) -> None:
        super().__init__(dataset, batch_size=None, **kwargs)
        self._position_fn = position_fn
        self._passes = 0

    def __iter__(self):
        epoch, skip = self._position_fn() if self._position_fn is not None else (self._passes, 0)
        self.dataset.set_epoch(epoch, skip)
        self._passes += 1
        return super().__iter__()


def make_loader(stream: WindowStream, num_workers: int, position_fn: PositionFn | None = None) -> EpochDataLoader:
    """A loader over ``stream`` with as many workers as there are shards to share (at most).

    Workers decode, cut windows and compute features; they persist across epochs (the
    stream counts its passes, so each epoch still shuffles anew) and batches are pinned
    for the copy to a GPU. The loader draws its worker seeds from its own generator, never
    from the global one the model's dropout uses (a resumed run restores that one).
    """
    workers = min(num_workers, len(stream.urls))
    return EpochDataLoader(
        stream, position_fn=position_fn, num_workers=workers, pin_memory=torch.cuda.is_available(),
        prefetch_factor=2 if workers else None, persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(stream.seed),
    )
