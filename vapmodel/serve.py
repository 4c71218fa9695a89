"""`vapmodel serve`: MM-VAP over WebSocket, one live stream per client, safe to leave running.

Each client sends one binary message per 40 ms frame (:mod:`vapmodel.protocol`) and gets
one JSON answer per frame. Every connection has its own streaming predictor (its own
caches and face trackers over the one shared model), a bounded queue of frames waiting
for the model, and a rate limit. Decoding and model steps run in a thread pool, never
on the event loop, and each client has at most one step in flight: a slow, flooding or
broken client fills only its own queue and is dropped; the others keep their pace.

Safety rules (docs/live.md):

- binds 127.0.0.1 unless told otherwise; any other address needs a shared token,
  checked on connect (``Authorization: Bearer TOKEN`` or ``?token=TOKEN``) with a
  constant-time comparison;
- bounded: message size (the WebSocket layer closes with 1009 above it), frame rate
  (token bucket: ``max_fps`` with a burst of ``burst_frames``), frames waiting per client
  (``max_pending``), clients (``max_clients``), silence (``idle_timeout_s``, counted only
  while none of the client's messages waits for the server); a client over a limit gets a
  JSON error and is disconnected, nothing is buffered without limit;
- pictures: each one's size is read from its header and refused above
  ``max_picture_pixels`` before any decoding, and each client's decoding may hold a worker
  thread for at most ``max_decode_share`` of the time on average (measured, a token bucket
  with one second of burst): a client over it waits, so it delays only itself;
- a malformed message gets a JSON error (with its ``seq``, in order with the answers) and
  the stream goes on; a client that leaves mid-stream frees its stream state at once;
- every drop is logged as a warning with its reason (a close begun by the WebSocket layer
  with its code, e.g. 1009), which ``vapmodel serve -q`` keeps.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import asdict, dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from vapdata.constants import CROP_SIZE, SAMPLES_PER_FRAME
from vapdata.errors import UsageError
from vapmodel.backbone_names import training_setting
from vapmodel.frames import step_frame
from vapmodel.protocol import (
    MAX_PICTURE_PIXELS,
    PROTOCOL_VERSION,
    ProtocolError,
    answer_message,
    control_message,
    decode_frame,
    error_message,
)

log = logging.getLogger("vapmodel.serve")
TOKEN_ENV = "VAPMODEL_TOKEN"
CLOSE_POLICY, CLOSE_TRY_LATER, CLOSE_INTERNAL = 1008, 1013, 1011
CLOSE_NORMAL = (1000, 1001)  # a close with any other code is a drop, logged as a warning
CLOSE_TIMEOUT_S = 2.0  # a client that does not finish the closing handshake is cut off after this
RESET = object()  # queue item: reset this client's stream


class ServeError(UsageError, ValueError):
    """A server setting that is unsafe or impossible; the message says how to fix it."""


@dataclass(frozen=True)
class ServerLimits:
    """Bounds on what one server and each of its clients may use."""

    max_clients: int = 4
    max_message_bytes: int = 1 << 20  # two 1280x720 JPEG camera frames fit easily
    max_fps: float = 100.0  # 4x real time: a client may catch up after a hiccup, not flood
    burst_frames: int = 25  # frames accepted at once above the rate (1 s of network jitter)
    max_pending: int = 25  # frames received but not answered yet, per client
    idle_timeout_s: float = 30.0  # a client that sends nothing for this long is disconnected
    max_picture_pixels: int = MAX_PICTURE_PIXELS  # per picture, read from its header (4K UHD)
    max_decode_share: float = 0.5  # of a worker's time (~ a CPU core), per client, decoding pictures

    def __post_init__(self) -> None:
        numbers = asdict(self)
        bad = [name for name, value in numbers.items() if not value > 0]
        if bad:
            raise ServeError(f"server limits must be > 0: {', '.join(f'{n}={numbers[n]}' for n in bad)}")


DEFAULT_LIMITS = ServerLimits()


class RateLimiter:
    """Token bucket: ``rate`` tokens per second on average, at most ``burst`` saved up.

    Frames take one token each (:meth:`allow`); a cost known only afterwards (decoding
    time) is charged afterwards (:meth:`charge`) and may leave a debt; :meth:`wait_s` says how
    long paying it off takes.
    """

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens = float(burst)
        self.last = clock()

    def _refill(self) -> None:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now

    def allow(self) -> bool:
        self._refill()
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True

    def charge(self, amount: float) -> None:
        self._refill()
        self.tokens -= amount

    def wait_s(self) -> float:
        """Seconds until the bucket is out of debt (0 when it is not in debt)."""
        self._refill()
        return max(0.0, -self.tokens / self.rate)


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1); False for anything else."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_binding(host: str, token: str | None) -> None:
    """Refuse to listen beyond this machine without a token."""
    if not is_loopback(host) and not token:
        raise ServeError(
            f"--host {host} accepts connections from other machines: give a shared secret with "
            f"--token or the {TOKEN_ENV} environment variable (clients send it on connect)"
        )


def supplied_token(path: str, headers: Any) -> str:
    """The token a client sent: ``Authorization: Bearer TOKEN``, else the ``token`` query
    parameter; "" (no token) when either is given more than once (ambiguous)."""
    authorizations = headers.get_all("Authorization")
    if len(authorizations) > 1:
        return ""
    if authorizations and authorizations[0].lower().startswith("bearer "):
        return authorizations[0][7:].strip()
    tokens = parse_qs(urlsplit(path).query).get("token", [])
    return tokens[0] if len(tokens) == 1 else ""


class ClientStream:
    """One client's stream: its predictor, rate limit and counters; dropped when it leaves."""

    def __init__(self, predictor: Any, limits: ServerLimits, peer: str, moments: Any = None) -> None:
        self.predictor = predictor
        self.moments = moments  # a vapmodel.predicted_events.MomentTracker, or None
        self.limiter = RateLimiter(limits.max_fps, limits.burst_frames)
        self.decoding = RateLimiter(limits.max_decode_share, limits.max_decode_share)  # worker s per s
        self.max_picture_pixels = limits.max_picture_pixels
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=limits.max_pending)
        self.peer = peer
        self.frames = 0
        self.waiting = 0  # messages received and not answered yet: the server is working
        self.last_activity = time.monotonic()  # the last message received or answer sent

    def idle_left_s(self, timeout_s: float) -> float:
        """How long the client may still send nothing; the clock runs only while nothing of it waits."""
        if self.waiting:
            return timeout_s
        return timeout_s - (time.monotonic() - self.last_activity)

    def answer(self, data: bytes, received: float) -> str:
        """Decode one frame, step the model, and return the JSON answer (runs in a worker thread)."""
        seq, frame = self.decode(data)
        out, face = step_frame(self.predictor, frame)
        self.frames += 1
        extra = {} if self.moments is None else {"moments": self.moments.announce(out)}
        return answer_message(seq, out, face, (time.perf_counter() - received) * 1000.0, **extra)

    def decode(self, data: bytes) -> tuple[int, Any]:
        """(seq, frame) of a frame message; the time it holds this worker thread is charged to the
        client's decode budget (worker time is what the other clients would wait for)."""
        started = time.perf_counter()
        try:
            return decode_frame(data, self.max_picture_pixels)
        finally:
            self.decoding.charge(time.perf_counter() - started)

    def reset(self) -> None:
        """Start the stream again at frame 0 (runs in a worker thread)."""
        self.predictor.reset()
        if self.moments is not None:
            self.moments.reset()


class StreamServer:
    """The server: shared model, per-client streams, limits and the optional token."""

    def __init__(
        self,
        new_predictor: Callable[[], Any],
        limits: ServerLimits = DEFAULT_LIMITS,
        token: str | None = None,
        workers: int | None = None,
        info: dict[str, Any] | None = None,
        new_moments: Callable[[], Any] = lambda: None,
    ) -> None:
        self.new_predictor = new_predictor
        self.new_moments = new_moments  # per stream: the moment tracker of its answers, or None
        self.limits = limits
        self.token = token or None
        self.pool = ThreadPoolExecutor(max_workers=workers or min(limits.max_clients, os.cpu_count() or 1),
                                       thread_name_prefix="vap-step")  # fmt: skip
        self.info = info or {}
        self.streams: set[ClientStream] = set()

    def hello(self, predictor: Any, **extra: Any) -> str:
        """The first message of every connection: formats, rates and limits the client must keep
        (``extra``: more keys, last, such as a room seat's ``room``)."""
        return json.dumps({
            "type": "hello", "protocol": PROTOCOL_VERSION, "frame_hz": predictor.frame_hz,
            "samples_per_frame": SAMPLES_PER_FRAME, "crop_size": CROP_SIZE,
            "context_frames": predictor.context_frames, "limits": asdict(self.limits), **self.info, **extra,
        })  # fmt: skip

    def process_request(self, connection: ServerConnection, request: Any) -> Any:
        """Reject a connection without the right token before the WebSocket handshake."""
        if self.token is None:
            return None
        supplied = supplied_token(request.path, request.headers).encode()
        if hmac.compare_digest(supplied, self.token.encode()):
            return None
        log.warning("rejected %s: missing or wrong token", connection.remote_address)
        return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")

    async def handler(self, connection: ServerConnection) -> None:
        """One client, from hello to disconnect."""
        if len(self.streams) >= self.limits.max_clients:
            await _fail(connection, "server_full", f"{self.limits.max_clients} clients already", CLOSE_TRY_LATER)
            return
        stream = ClientStream(self.new_predictor(), self.limits, str(connection.remote_address), self.new_moments())
        self.streams.add(stream)
        log.info("client %s connected (%d active)", stream.peer, len(self.streams))
        answering = asyncio.create_task(self._answer(connection, stream))
        try:
            await connection.send(self.hello(stream.predictor))
            await self._receive(connection, stream, answering)
        except ConnectionClosed as closed:
            _log_drop(stream.peer, closed)
        finally:
            answering.cancel()
            await asyncio.gather(answering, return_exceptions=True)
            self.streams.discard(stream)
            log.info("client %s left after %d frames (%d active)", stream.peer, stream.frames, len(self.streams))

    async def _receive(self, connection: ServerConnection, stream: ClientStream, answering: asyncio.Task) -> None:
        """Queue the client's messages for the model; enforce the rate, queue and idle limits."""
        limits = self.limits
        while not answering.done():
            message = await _next_message(connection, stream, limits.idle_timeout_s)
            if message is None:
                await _fail(connection, "idle", f"no message for {limits.idle_timeout_s:g} s", CLOSE_POLICY)
                return
            stream.last_activity = time.monotonic()
            if not stream.limiter.allow():
                await _fail(connection, "too_fast", f"more than {limits.max_fps:g} messages/s", CLOSE_POLICY)
                return
            item = self._control(message) if isinstance(message, str) else (message, time.perf_counter())
            if stream.queue.full():
                await _fail(connection, "too_fast", self._full_queue(stream), CLOSE_POLICY)
                return
            stream.waiting += 1
            stream.queue.put_nowait(item)  # an error answer queues too: answers keep their order

    def _full_queue(self, stream: ClientStream) -> str:
        """Why a client's queue is full: the model, or its own pictures' decoding budget."""
        message = f"{self.limits.max_pending} frames already wait for the model"
        if stream.decoding.wait_s() > 0:
            message += (f" (its pictures take more than max_decode_share={self.limits.max_decode_share:g} of a "
                        "worker's time to decode: send smaller pictures, JPEG rather than PNG, or face crops)")  # fmt: skip
        return message

    @staticmethod
    def _control(text: str) -> object:
        """RESET for a reset request, else the JSON error to send back."""
        try:
            control_message(text)
        except ProtocolError as error:
            return error_message("bad_message", str(error), fatal=False, seq=error.seq)
        return RESET

    async def _answer(self, connection: ServerConnection, stream: ClientStream) -> None:
        """Step the model on the queued frames, one at a time, off the event loop."""
        loop = asyncio.get_running_loop()
        while True:
            item = await stream.queue.get()
            try:
                if isinstance(item, str):
                    reply = item
                elif item is RESET:
                    await loop.run_in_executor(self.pool, stream.reset)
                    reply = json.dumps({"type": "reset", "frame": 0})
                else:
                    await asyncio.sleep(stream.decoding.wait_s())  # over its decode budget: it waits
                    reply = await loop.run_in_executor(self.pool, stream.answer, *item)
            except ProtocolError as error:
                reply = error_message("bad_message", str(error), fatal=False, seq=error.seq)
            except Exception as error:  # a model failure ends this stream, never the server
                log.exception("stream of %s failed", stream.peer)
                await _fail(connection, "internal", f"{type(error).__name__}: {error}", CLOSE_INTERNAL)
                return
            await connection.send(reply)
            stream.waiting -= 1
            stream.last_activity = time.monotonic()

    @asynccontextmanager
    async def running(self, host: str = "127.0.0.1", port: int = 0):
        """Serve on ``host:port`` (port 0: any free one) while the context is open."""
        check_binding(host, self.token)
        server: Server = await serve(
            self.handler, host, port, process_request=self.process_request,
            max_size=self.limits.max_message_bytes, max_queue=4, compression=None, close_timeout=CLOSE_TIMEOUT_S,
        )  # fmt: skip
        try:
            yield server
        finally:
            server.close()
            await server.wait_closed()

    async def run_forever(self, host: str, port: int, ready: Callable[[str], None] | None = None) -> None:
        """Serve until cancelled (Ctrl-C); ``ready`` gets the "serving on ws://..." line (default: stdout)."""
        ready = ready or (lambda line: print(line, flush=True))
        async with self.running(host, port) as server:
            bound = server.sockets[0].getsockname()
            ready(f"serving MM-VAP on ws://{bound[0]}:{bound[1]} (protocol {PROTOCOL_VERSION}; "
                  f"token {'required' if self.token else 'off: loopback only'})")  # fmt: skip
            await server.serve_forever()

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


def predictor_factory(run_dir: Path, weights: str = "best", threads: int = 1, engine: Path | None = None,
                      providers: list[str] | None = None) -> tuple[Callable[[], Any], dict[str, Any]]:
    """Per-client predictors over one copy of the run's weights (its frontend through ``engine``
    if given), and what the hello says about the model."""
    from vapmodel.runs import RunError
    from vapmodel.stream import StreamingError, load_predictor

    try:
        base = load_predictor(run_dir, weights, threads, engine, providers)
    except (RunError, StreamingError) as error:
        raise ServeError(str(error)) from None
    config = base.model.config
    info = {"model": {"run": Path(run_dir).name, "weights": weights, "causal": base.model.causal,
                      "training": training_setting(base.model.backbone.batchnorm),
                      "modality": config.modality, "backbone": type(base.model.backbone).__name__}}  # fmt: skip
    return base.new_stream, info


async def _next_message(connection: ServerConnection, stream: ClientStream, timeout_s: float) -> str | bytes | None:
    """The client's next message, or None once it has been idle for ``timeout_s``.

    Time the server spends on the client's messages (queued or being answered) is not
    idle time: a client waiting for a slow answer is not dropped for silence.
    """
    while True:
        try:
            async with asyncio.timeout(stream.idle_left_s(timeout_s)):
                return await connection.recv()  # cancelling recv loses no message
        except TimeoutError:
            if stream.idle_left_s(timeout_s) <= 0:
                return None


def _log_drop(peer: str, closed: ConnectionClosed) -> None:
    """Log, as a warning with its code and reason, a close the server's WebSocket layer began
    (1009 message too big, 1002 protocol error, 1011 keepalive ping timeout, ...)."""
    sent = closed.sent
    if sent is not None and closed.rcvd_then_sent is not True and sent.code not in CLOSE_NORMAL:
        log.warning("closing %s: %s", peer, sent)


async def _fail(connection: ServerConnection, code: str, message: str, close_code: int) -> None:
    """Send a fatal JSON error and close the connection.

    What the client sent meanwhile is read and discarded while closing: a flooding client
    has filled the connection's small receive queue, and until it is drained the client's
    closing frame would never be read.
    """
    log.warning("closing %s: %s (%s)", connection.remote_address, message, code)
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):  # a client that reads nothing gets no error
            await connection.send(error_message(code, message, fatal=True))
    except ConnectionClosed:
        return
    except TimeoutError:
        pass
    closing = asyncio.create_task(connection.close(close_code, code))
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            async for _ in connection:
                pass
    except (ConnectionClosed, TimeoutError):
        pass
    await closing
