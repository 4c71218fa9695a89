"""Bounded buffers of a session build: each stream is held one chunk at a time.

:class:`RollingBuffer` keeps a window over a stream of blocks in one array allocated
once; :class:`FaceBuffer` packs a speaker's crops, crop boxes and face flags in such a buffer;
:class:`ChunkStorage` owns both speakers' arrays so a chunk is a set of views.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict
from typing import Any

import numpy as np

from vapdata.build.media import FaceSource
from vapdata.constants import CROP_SIZE, NO_FACE_GREY, SAMPLES_PER_FRAME


class RollingBuffer:
    """A window over a stream of array blocks (axis 0), pulled on demand, in one fixed array.

    ``take(start, end)`` returns items [start, end) of the stream (``end - start`` at most
    the capacity, ``len(storage)``); items before ``start`` are forgotten. The items live
    in ``storage``, allocated once by the caller and reused, so memory is the capacity
    plus the unused part of one block, whatever the stream length, and nothing is
    reallocated per request. The result is ``storage[:end - start]``, valid until the next
    ``take``. Past the end of the stream it is padded with ``fill``.
    """

    def __init__(self, blocks: Iterable[np.ndarray], storage: np.ndarray, fill: Any = 0) -> None:
        if len(storage) < 1:
            raise ValueError("the storage of a RollingBuffer must hold at least one item")
        self._blocks = iter(blocks)
        self._data = storage
        self._pending: np.ndarray | None = None  # the part of a block that did not fit yet
        self.capacity = len(storage)
        self.start = 0  # stream index of the first item held
        self.end = 0  # stream index after the last item held
        self.fill = fill
        self.exhausted = False

    def take(self, start: int, end: int) -> np.ndarray:
        if start < self.start:
            raise ValueError(f"items before {self.start} were already dropped (asked {start})")
        if end - start > self.capacity:
            raise ValueError(f"asked {end - start} items, the buffer holds {self.capacity}")
        self._drop_before(start)
        while self.end < end and self._pull():
            pass
        held = max(0, min(end, self.end) - start)
        out = self._data[: end - start]
        out[held:] = self.fill
        return out

    def drain(self) -> None:
        """Consume the rest of the stream without keeping it (so its statistics are final)."""
        self._pending = None
        for _ in self._blocks:
            pass
        self.exhausted = True

    def _drop_before(self, start: int) -> None:
        """Forget items before ``start``: move the kept ones to the front of the array."""
        keep = max(0, self.end - start)
        shift = start - self.start
        # pieces of at most ``shift`` items never overlap their destination
        for offset in range(0, keep if shift else 0, max(shift, 1)):
            size = min(shift, keep - offset)
            self._data[offset : offset + size] = self._data[shift + offset : shift + offset + size]
        if start > self.end:
            self._skip_to(start)
        self.start = start

    def _skip_to(self, start: int) -> None:
        """Pull and discard the stream up to item ``start`` (nothing is held)."""
        while self.end < start:
            block = self._next_block()
            if block is None:  # exhausted: everything from here on is padding
                self.end = start
                return
            used = min(len(block), start - self.end)
            self._pending = block[used:] if used < len(block) else None
            self.end += used

    def _pull(self) -> bool:
        """Append (part of) the next block; False once the stream is exhausted."""
        block = self._next_block()
        if block is None:
            return False
        position = self.end - self.start
        room = self.capacity - position
        self._data[position : position + min(room, len(block))] = block[:room]
        self._pending = block[room:] if len(block) > room else None
        self.end += min(room, len(block))
        return True

    def _next_block(self) -> np.ndarray | None:
        if self._pending is not None:
            block, self._pending = self._pending, None
            return block
        while not self.exhausted:
            block = next(self._blocks, None)
            if block is None:
                self.exhausted = True
            elif len(block):
                return np.asarray(block)
        return None


BOX_BYTES = 4 * 4  # a crop box x0, y0, x1, y1 as float32
PIXELS_AT = 1 + BOX_BYTES
FACE_ROW = PIXELS_AT + CROP_SIZE * CROP_SIZE  # one packed face frame: [present, box, pixels]


class FaceBuffer:
    """Rolling crops, crop boxes and face-present flags of one speaker on the timeline.

    ``storage`` is a ``(capacity, FACE_ROW)`` uint8 array of rows [present, box bytes,
    pixels...]; frames without a face get a grey crop and a NaN box.
    """

    def __init__(
        self, source: FaceSource | None, storage: np.ndarray, absent_before: int = 0
    ) -> None:
        self.source = source
        self.absent_before = absent_before
        blocks = _face_rows(source) if source is not None else iter(())
        self._buffer = RollingBuffer(blocks, storage, fill=0)

    def take(self, start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
        """(crops (n, 112, 112) uint8, present (n,) bool) for frames [start, end).

        The crops are a view into the buffer, valid until the next ``take``.
        """
        packed = self._buffer.take(start, end)
        present = packed[:, 0].astype(bool)
        present[: max(0, self.absent_before - start)] = False
        crops = packed[:, PIXELS_AT:].reshape(-1, CROP_SIZE, CROP_SIZE)
        crops[~present] = NO_FACE_GREY
        packed[~present, 1:PIXELS_AT] = NAN_BOX_BYTES
        return crops, present

    def stats(self) -> dict:
        if self.source is None:
            return {"video": False, "coverage": 0.0}
        out = {"video": True, **_as_dict(getattr(self.source, "stats", None))}
        timeline = getattr(self.source, "timeline", None)
        if timeline is not None:
            out["decode"] = _as_dict(timeline.stats)
        return out


def _as_dict(value: Any) -> dict:
    if value is None:
        return {}
    if hasattr(value, "to_dict"):
        return value.to_dict()
    return asdict(value) if hasattr(value, "__dataclass_fields__") else dict(value)


NAN_BOX_BYTES = np.full(4, np.nan, np.float32).view(np.uint8)


def _face_rows(source: FaceSource) -> Iterator[np.ndarray]:
    """Each face frame as a one-row uint8 block [present, crop box bytes, crop pixels...]."""
    for face in source:
        row = np.empty((1, FACE_ROW), np.uint8)
        row[0, 0] = bool(face.present)
        box = NAN_BOX_BYTES if face.crop_box is None else np.asarray(face.crop_box, np.float32)
        row[0, 1:PIXELS_AT] = box.view(np.uint8)
        row[0, PIXELS_AT:] = np.asarray(face.crop, np.uint8).reshape(-1)
        yield row


class ChunkStorage:
    """Both speakers' rolling audio and face rows, one array per kind, allocated once.

    The rolling buffers fill ``audio[s]`` and ``face_rows[s]`` in place; as both speakers
    are always asked for the same span, the chunk's ``(2, ...)`` audio and faces are views
    of these arrays: building a chunk copies and allocates nothing large.
    """

    def __init__(self, capacity_frames: int) -> None:
        self.capacity_frames = capacity_frames
        self.audio = np.empty((2, capacity_frames * SAMPLES_PER_FRAME), np.float32)
        self.face_rows = np.empty((2, capacity_frames, FACE_ROW), np.uint8)

    def faces(self, n_frames: int) -> np.ndarray:
        """(2, n_frames, 112, 112) view of the crops held."""
        return self.face_rows[:, :n_frames, PIXELS_AT:].reshape(2, n_frames, CROP_SIZE, CROP_SIZE)

    def boxes(self, n_frames: int) -> np.ndarray:
        """(n_frames, 2, 4) float32 crop boxes held (a small copy; NaN without a face)."""
        packed = np.ascontiguousarray(self.face_rows[:, :n_frames, 1:PIXELS_AT])
        return packed.view(np.float32).transpose(1, 0, 2).copy()
