"""Two-device rooms: the two sides of a video call joined into one model stream.

A page opened with ``?room=NAME&speaker=a`` on one machine and ``&speaker=b`` on another
sends its own speaker's audio (its channel of the frame) and camera; the server pairs
their frames into one stereo frame for one model stream and sends every answer to both.

Pairing is by arrival, through a bounded jitter buffer (:class:`JitterBuffer`): a frame
waits for the other seat's next frame at most ``depth`` frames (``depth`` x 40 ms, the
latency the buffer may add); past that it is stepped without it (that seat silent and
without a face for the frame: counted as *missing*), and that seat's frame for the slot,
should it still come, is *late*: dropped and counted (at most ``2 x depth`` of them are
remembered, so a device that paused is not punished for long once it resumes). A seat
whose frames keep coming late at the normal pace (it started or resumed more than
``depth`` frames behind the other) would lose every frame; after ``2 x depth`` late frames
in a row it is re-aligned instead: what it owes is forgotten and its frames are paired
with the other seat's from then on. A seat alone in its room is stepped at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from vapdata.constants import SAMPLES_PER_FRAME, SPEAKER_KEYS
from vapmodel.frames import FrameInput, step_frame
from vapmodel.protocol import ProtocolError, answer_message, error_message
from vapmodel.serve import (
    CLOSE_INTERNAL,
    CLOSE_POLICY,
    CLOSE_TRY_LATER,
    RESET,
    ClientStream,
    _fail,
    _log_drop,
)
from vapmodel.stream import N_SPEAKERS

log = logging.getLogger("vapmodel.serve")
ROOM_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
DEFAULT_DEPTH = 5  # frames: the jitter buffer adds at most 200 ms


@dataclass
class Pending:
    """One seat's decoded frame, waiting for the other seat's."""

    seq: int
    frame: FrameInput
    received: float  # time.perf_counter() when it arrived


@dataclass
class JitterBuffer:
    """Pairs the two seats' frames in arrival order; bounded wait, late frames dropped and counted."""

    depth: int = DEFAULT_DEPTH
    present: list[bool] = field(default_factory=lambda: [False, False])
    queues: tuple[deque, deque] = field(default_factory=lambda: (deque(), deque()))
    owed: list[int] = field(default_factory=lambda: [0, 0])  # slots stepped without the seat: its next frames are late
    late: list[int] = field(default_factory=lambda: [0, 0])
    missing: list[int] = field(default_factory=lambda: [0, 0])
    late_in_a_row: list[int] = field(default_factory=lambda: [0, 0])

    def join(self, seat: int) -> None:
        self.present[seat] = True

    def leave(self, seat: int) -> list[Pending]:
        """The seat is gone: forget what it owes; its queued frames are dropped (returned)."""
        self.present[seat], self.owed[seat] = False, 0
        dropped = list(self.queues[seat])
        self.queues[seat].clear()
        return dropped

    def push(self, seat: int, item: Pending) -> bool:
        """Queue a seat's frame; False (dropped, counted late) when its slot was already stepped
        (and the seat has not been late ``2 x depth`` times in a row: then it is re-aligned)."""
        if self.owed[seat] > 0 and self.late_in_a_row[seat] < 2 * self.depth:
            self.owed[seat] -= 1
            self.late[seat] += 1
            self.late_in_a_row[seat] += 1
            return False
        self.owed[seat] = self.late_in_a_row[seat] = 0
        self.queues[seat].append(item)
        return True

    def ready(self) -> list[tuple[Pending | None, Pending | None]]:
        """The frames to step now, in order: pairs, or one seat's frame once it has waited too long."""
        steps = []
        while True:
            if all(self.queues):
                steps.append((self.queues[0].popleft(), self.queues[1].popleft()))
                continue
            waiting = [seat for seat in (0, 1) if self.queues[seat]]
            if not waiting:
                return steps
            seat, other = waiting[0], 1 - waiting[0]
            if self.present[other] and len(self.queues[seat]) <= self.depth:
                return steps
            pair: list[Pending | None] = [None, None]
            pair[seat] = self.queues[seat].popleft()
            if self.present[other]:
                self.owed[other] = min(self.owed[other] + 1, 2 * self.depth)
                self.missing[other] += 1
            steps.append((pair[0], pair[1]))


def joined_frame(pair: tuple[Pending | None, Pending | None]) -> FrameInput:
    """One model frame from the two seats' frames: each seat gives its own channel and camera."""
    audio = np.zeros((N_SPEAKERS, SAMPLES_PER_FRAME), np.float32)
    cameras: list[np.ndarray | None] = [None, None]
    for seat, item in enumerate(pair):
        if item is not None:
            audio[seat] = item.frame.audio[seat]
            if item.frame.frames is not None:
                cameras[seat] = item.frame.frames[seat]
    has_camera = any(item is not None and item.frame.frames is not None for item in pair)
    return FrameInput(audio, frames=tuple(cameras) if has_camera else None)


def check_room_frame(seq: int, frame: FrameInput) -> None:
    """Rooms take audio only or camera frames (the server tracks the faces), not crops."""
    if frame.faces is not None:
        raise ProtocolError("a room takes camera frames (pictures kind 3) or audio only, not face crops", seq)


class Room:
    """One model stream for two seats: the jitter buffer, the stepping task, both connections."""

    def __init__(self, name: str, predictor: Any, moments: Any, pool: Any, depth: int, max_pending: int) -> None:
        self.name, self.predictor, self.moments, self.pool = name, predictor, moments, pool
        self.buffer = JitterBuffer(depth)
        self.connections: list[ServerConnection | None] = [None, None]
        self.seats: list[ClientStream | None] = [None, None]
        self.steps: asyncio.Queue = asyncio.Queue(maxsize=max_pending)
        self.stepping: asyncio.Task | None = None
        self.frames = 0

    def info(self, seat: int) -> dict[str, Any]:
        """What a seat's hello says about the room."""
        depth = self.buffer.depth
        return {"name": self.name, "speaker": SPEAKER_KEYS[seat], "buffer_frames": depth,
                "buffer_ms": depth * 1000 // self.predictor.frame_hz}  # fmt: skip

    def counters(self) -> dict[str, Any]:
        """The room's part of every answer: who is there, and the frames each seat missed or sent late."""
        return {"name": self.name, "present": list(self.buffer.present), "late": list(self.buffer.late),
                "missing": list(self.buffer.missing)}  # fmt: skip

    def join(self, seat: int, connection: ServerConnection, stream: ClientStream) -> None:
        self.connections[seat], self.seats[seat] = connection, stream
        self.buffer.join(seat)
        if self.stepping is None:
            self.stepping = asyncio.create_task(self._step_forever())

    async def leave(self, seat: int) -> bool:
        """Free the seat; True when the room is empty (its stepping task is then stopped)."""
        self.connections[seat] = self.seats[seat] = None
        self.buffer.leave(seat)
        with contextlib.suppress(OverflowError):  # the other seat's waiting frames; its own loop reports overflow
            await self._queue_ready()
        if any(self.connections):
            return False
        if self.stepping is not None:
            self.stepping.cancel()
            await asyncio.gather(self.stepping, return_exceptions=True)
        return True

    async def push(self, seat: int, item: Pending) -> bool:
        """A seat's decoded frame; False when it came too late and was dropped."""
        if not self.buffer.push(seat, item):
            return False
        await self._queue_ready()
        return True

    async def reset(self) -> None:
        """A seat asked for a new stream: both seats get the reset answer (queued behind earlier frames)."""
        await self.steps.put(RESET)

    async def _queue_ready(self) -> None:
        for pair in self.buffer.ready():
            if self.steps.full():
                raise OverflowError(f"{self.steps.maxsize} room frames already wait for the model")
            self.steps.put_nowait(pair)

    def _step(self, pair: tuple[Pending | None, Pending | None]) -> tuple[Any, np.ndarray, list]:
        """The model step of one joined frame (runs in a worker thread)."""
        out, face = step_frame(self.predictor, joined_frame(pair))
        moments = [] if self.moments is None else self.moments.announce(out)
        return out, face, moments

    def _reset(self) -> None:
        self.predictor.reset()
        if self.moments is not None:
            self.moments.reset()

    async def _step_forever(self) -> None:
        """Step the joined frames in order, off the event loop, and answer both seats."""
        loop = asyncio.get_running_loop()
        while True:
            pair = await self.steps.get()
            try:
                if pair is RESET:
                    await loop.run_in_executor(self.pool, self._reset)
                    await self._send_all([json.dumps({"type": "reset", "frame": 0})] * N_SPEAKERS)
                    continue
                out, face, moments = await loop.run_in_executor(self.pool, self._step, pair)
            except Exception as error:  # a model failure ends this room, never the server
                log.exception("room %s failed", self.name)
                for connection in filter(None, self.connections):
                    await _fail(connection, "internal", f"{type(error).__name__}: {error}", CLOSE_INTERNAL)
                return
            self.frames += 1
            await self._send_all(self._answers(pair, out, face, moments))
            for seat, item in enumerate(pair):
                stream = self.seats[seat]
                if item is not None and stream is not None:
                    stream.waiting -= 1
                    stream.last_activity = time.monotonic()

    def _answers(self, pair: tuple[Pending | None, Pending | None], out: Any, face: np.ndarray, moments: list) -> list[str]:
        """Each seat's answer: the same outputs, its own frame's seq and latency (None, 0 where it had none)."""
        now, room, answers = time.perf_counter(), self.counters(), []
        for item in pair:
            seq, latency = (None, 0.0) if item is None else (item.seq, (now - item.received) * 1000.0)
            answers.append(answer_message(seq, out, face, latency, moments=moments, room=room))
        return answers

    async def _send_all(self, messages: list[str]) -> None:
        for connection, message in zip(self.connections, messages):
            if connection is not None:
                with contextlib.suppress(ConnectionClosed):
                    await connection.send(message)


class Rooms:
    """The server's rooms by name, created by their first seat and dropped with their last."""

    def __init__(self, server: Any, depth: int = DEFAULT_DEPTH) -> None:
        self.server, self.depth = server, depth
        self.rooms: dict[str, Room] = {}

    async def handler(self, connection: ServerConnection, name: str, speaker: str) -> None:
        """One seat of a room, from hello to disconnect."""
        server, limits = self.server, self.server.limits
        if not ROOM_NAME.fullmatch(name) or speaker not in SPEAKER_KEYS:
            await _fail(connection, "bad_room", "room needs a name of 1-64 letters, digits, _ or - and speaker=a or b", CLOSE_POLICY)
            return
        if len(server.streams) >= limits.max_clients:  # room seats count among the server's streams
            await _fail(connection, "server_full", f"{limits.max_clients} clients already", CLOSE_TRY_LATER)
            return
        seat = SPEAKER_KEYS.index(speaker)
        room = self.rooms.get(name) or Room(name, server.new_predictor(), server.new_moments(), server.pool,
                                            self.depth, limits.max_pending)  # fmt: skip
        if room.connections[seat] is not None:
            await _fail(connection, "seat_taken", f"room {name} already has speaker {speaker}", CLOSE_TRY_LATER)
            return
        self.rooms[name] = room
        stream = ClientStream(None, limits, str(connection.remote_address))
        server.streams.add(stream)
        room.join(seat, connection, stream)
        log.info("client %s joined room %s as speaker %s", stream.peer, name, speaker)
        seating = asyncio.create_task(self._seat(connection, room, seat, stream))
        try:
            await connection.send(server.hello(room.predictor, room=room.info(seat)))
            await server._receive(connection, stream, seating)
        except ConnectionClosed as closed:
            _log_drop(stream.peer, closed)
        finally:
            seating.cancel()
            await asyncio.gather(seating, return_exceptions=True)
            server.streams.discard(stream)
            if await room.leave(seat):
                self.rooms.pop(name, None)
            log.info("client %s left room %s (%d room frames)", stream.peer, name, room.frames)

    async def _seat(self, connection: ServerConnection, room: Room, seat: int, stream: ClientStream) -> None:
        """Decode a seat's queued messages (off the event loop) and hand its frames to the room."""
        loop = asyncio.get_running_loop()
        while True:
            item = await stream.queue.get()
            if isinstance(item, str) or item is RESET:
                if item is RESET:
                    await room.reset()
                else:
                    await connection.send(item)
                stream.waiting -= 1
                continue
            data, received = item
            try:
                await asyncio.sleep(stream.decoding.wait_s())
                seq, frame = await loop.run_in_executor(room.pool, stream.decode, data)
                check_room_frame(seq, frame)
                on_time = await room.push(seat, Pending(seq, frame, received))
            except ProtocolError as error:
                on_time = None
                await connection.send(error_message("bad_message", str(error), fatal=False, seq=error.seq))
            except OverflowError as error:
                await _fail(connection, "too_fast", str(error), CLOSE_POLICY)
                return
            if on_time is False:
                await connection.send(error_message("late", f"frame {seq} came after the room stepped its slot "
                                                    f"(jitter buffer {room.buffer.depth} frames)", fatal=False, seq=seq))  # fmt: skip
            if not on_time:
                stream.waiting -= 1
