"""A `vapmodel serve` harness for tests: a server in a background thread, a model stand-in,
and client calls that always time out, so a broken server fails a test instead of hanging it.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace

import numpy as np
from helpers import tool_module
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vapdata.constants import SAMPLES_PER_FRAME
from vapmodel.frames import FrameInput
from vapmodel.protocol import encode_frame
from vapmodel.serve import ServerLimits, StreamServer

TIMEOUT = 10.0


class EchoPredictor:
    """A model stand-in: p_now is the frame's mean |audio|; ``delay_s`` makes each step slow."""

    frame_hz = 25
    context_frames = 10

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.frame = 0

    def step(self, audio, faces=None, mask=None):
        time.sleep(self.delay_s)
        level = np.abs(audio).mean(axis=1)
        out = SimpleNamespace(frame=self.frame, p_now=level, p_future=level, va=level,
                              mask=np.zeros(2, bool) if mask is None else mask)  # fmt: skip
        self.frame += 1
        return out

    def step_frames(self, audio, frames):
        """Camera frames: a face wherever a picture came."""
        return self.step(audio, None, np.array([frame is not None for frame in frames]))

    def reset(self) -> None:
        self.frame = 0


@contextmanager
def serving(server: StreamServer, host: str = "127.0.0.1", start_timeout: float = TIMEOUT) -> Iterator[int]:
    """Any StreamServer (or subclass) on ``host``:<free port> in a background thread; yields the port."""
    started, state = threading.Event(), {}

    async def serve_until_stopped() -> None:
        state["stop"] = asyncio.Event()
        async with server.running(host, 0) as ws_server:
            state["port"] = ws_server.sockets[0].getsockname()[1]
            started.set()
            await state["stop"].wait()

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_until_complete, args=(serve_until_stopped(),), daemon=True)
    thread.start()
    assert started.wait(start_timeout), "server did not start"
    try:
        yield state["port"]
    finally:
        loop.call_soon_threadsafe(state["stop"].set)
        thread.join(TIMEOUT)
        server.close()


@contextmanager
def running_server(
    new_predictor, limits: ServerLimits | None = None, token: str | None = None, workers: int = 4
) -> Iterator[tuple[StreamServer, str]]:
    """A StreamServer on 127.0.0.1:<free port> in a background thread; yields (server, url)."""
    server = StreamServer(new_predictor, limits or ServerLimits(), token, workers=workers)
    with serving(server) as port:
        yield server, f"ws://127.0.0.1:{port}"


def client(url: str, **kwargs):
    return connect(url, open_timeout=TIMEOUT, close_timeout=1, proxy=None, compression=None, **kwargs)


def hello_of(connection) -> dict:
    hello = json.loads(connection.recv(timeout=TIMEOUT))
    assert hello["type"] == "hello"
    return hello


def frame_bytes(seq: int, level: float = 0.25, **pictures) -> bytes:
    return encode_frame(seq, FrameInput(np.full((2, SAMPLES_PER_FRAME), level, np.float32), **pictures))


def send_until_closed(connection, messages: list[bytes]) -> None:
    """Send the messages; stop quietly where the server has closed the connection."""
    try:
        for message in messages:
            connection.send(message)
    except ConnectionClosed:
        pass


def replies_until_closed(connection) -> tuple[list[dict], ConnectionClosed]:
    """Every message up to the close, and the close itself."""
    replies = []
    while True:
        try:
            replies.append(json.loads(connection.recv(timeout=TIMEOUT)))
        except ConnectionClosed as closed:
            return replies, closed


def answers(connection, n: int) -> list[dict]:
    return [json.loads(connection.recv(timeout=TIMEOUT)) for _ in range(n)]


def wait_until(condition, timeout: float = TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def stream_client_main():
    """``main`` of tools/stream_client.py (a script, not a module of the package)."""
    return tool_module("stream_client").main
