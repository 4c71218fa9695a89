"""Stream a recording to `vapmodel serve` and write what comes back in `vapmodel predict`'s format.

    python tools/stream_client.py --url ws://127.0.0.1:8765 --audio A.wav B.wav \
        [--video A.mp4 B.mp4] --out answers.parquet [--fast] [--token SECRET]

Inputs are the same as `vapmodel predict` (--audio/--video, --manifest, --shards with
--session) and are read by the same code. Each 40 ms frame goes out as one protocol
message (docs/live.md): stereo PCM16, plus the stored face crops (shards) or the camera
frames (videos, as JPEG or lossless PNG with --picture png). At real-time pace by
default, one frame every 40 ms; ``--fast`` sends as fast as the server's advertised
``max_fps`` allows. At most ``max_pending / 2`` frames are in flight, so a server that
falls behind slows the client down instead of dropping it. Prints the round-trip and
server latencies at the end.

Audio samples that are not finite (NaN, inf in a float file) are set to 0 by the file
reader, with a warning naming the file; the encoder refuses any that reach it, since
PCM16 cannot carry them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from vapdata.cliutil import configure_logging
from vapdata.errors import InputError, VapError
from vapmodel.commands.predict import add_source_arguments, frame_source
from vapmodel.predict import (
    FrameSource,
    TableBuilder,
    check_table_path,
    write_table,
)
from vapmodel.protocol import encode_frame
from vapmodel.serve import TOKEN_ENV


class StreamClientError(InputError, RuntimeError):
    """The server refused the stream or ended it with an error."""


class AnswerCollector:
    """Receives the server's answers in order, releasing one in-flight slot per answer."""

    def __init__(self, frame_hz: int, slots: asyncio.Semaphore) -> None:
        self.builder = TableBuilder(frame_hz)
        self.slots = slots
        self.sent: dict[int, float] = {}
        self.round_trip_ms: list[float] = []
        self.server_ms: list[float] = []
        self.errors: list[str] = []

    async def run(self, connection, n_frames: int) -> None:
        answered = 0
        while answered < n_frames:
            message = json.loads(await connection.recv())
            if message.get("type") == "error":
                if message.get("fatal"):
                    raise StreamClientError(f"server: {message['code']}: {message['message']}")
                self.errors.append(message["message"])
                self.sent.pop(message.get("seq"), None)
                self.builder.add(*([np.nan, np.nan],) * 3, [False, False])  # keep one row per frame
            elif message.get("type") == "frame":
                self._add(message)
            else:
                continue
            answered += 1
            self.slots.release()

    def _add(self, message: dict) -> None:
        self.builder.add(message["p_now"], message["p_future"], message["va"], message["face"])
        self.round_trip_ms.append((time.perf_counter() - self.sent.pop(message["seq"])) * 1000.0)
        self.server_ms.append(message["latency_ms"])


async def stream_source(
    url: str, source: FrameSource, token: str | None = None, fast: bool = False, picture: str = ".jpg"
) -> AnswerCollector:
    """Send every frame of ``source``; return the collected answers and latencies."""
    headers = {"Authorization": f"Bearer {token}"} if token else None
    async with connect(url, additional_headers=headers, compression=None, max_size=1 << 20) as connection:
        hello = json.loads(await connection.recv())
        if hello.get("type") != "hello":
            raise StreamClientError(f"server: {hello.get('code')}: {hello.get('message')}")
        limits = hello["limits"]
        slots = asyncio.Semaphore(max(1, limits["max_pending"] // 2))
        collector = AnswerCollector(hello["frame_hz"], slots)
        receiving = asyncio.create_task(collector.run(connection, source.n_frames))
        rate = 0.9 * limits["max_fps"] if fast else hello["frame_hz"]
        try:
            await _send_all(connection, source, collector, slots, rate, picture)
            await receiving
        finally:
            receiving.cancel()
        return collector


async def _send_all(connection, source, collector, slots, rate: float, picture: str) -> None:
    loop = asyncio.get_running_loop()
    start = loop.time()
    for seq, frame in enumerate(source.frames):
        await slots.acquire()
        delay = start + seq / rate - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        data = await asyncio.to_thread(encode_frame, seq, frame, picture)
        collector.sent[seq] = time.perf_counter()
        await connection.send(data)


def latency_line(name: str, values: list[float]) -> str:
    if not values:
        return f"{name}: no answers"
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return f"{name}: p50 {p50:.1f} ms, p95 {p95:.1f} ms, p99 {p99:.1f} ms, max {max(values):.1f} ms"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="ws://127.0.0.1:8765")
    parser.add_argument("--token", default=None, help=f"shared secret (default: ${TOKEN_ENV})")
    add_source_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help=".parquet or .csv, as `vapmodel predict --out`")
    parser.add_argument("--fast", action="store_true", help="as fast as the server allows, not real time")
    parser.add_argument("--picture", choices=("jpg", "png"), default="jpg", help="camera frame encoding")
    args = parser.parse_args(argv)
    configure_logging("stream_client")  # the readers' warnings (a mixdown, repaired samples)
    try:
        check_table_path(args.out)
        source = frame_source(args)
        collector = asyncio.run(stream_source(args.url, source, args.token or os.environ.get(TOKEN_ENV),
                                              args.fast, f".{args.picture}"))  # fmt: skip
    except VapError as error:
        print(f"stream_client: error: {error}", file=sys.stderr)
        return error.exit_code
    except (OSError, ConnectionClosed) as error:
        print(f"stream_client: error: {args.url}: {error}", file=sys.stderr)
        return 2
    write_table(collector.builder.table(), args.out)
    print(f"{source.n_frames} frames of {source.name} streamed to {args.url}: {args.out}")
    print(latency_line("round trip", collector.round_trip_ms))
    print(latency_line("server", collector.server_ms))
    if collector.errors:
        print(f"{len(collector.errors)} frames answered with an error, first: {collector.errors[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
