"""`vapmodel serve --checkpoint RUN [--host 127.0.0.1] [--port 8765] [--token SECRET]`.

A WebSocket server that streams the run's model live: 40 ms frames in (stereo PCM16,
optionally face crops or camera frames), one JSON answer per frame out. The protocol,
the limits and the safety rules are in docs/live.md. Connections and drops are logged
(info; ``-q`` keeps the server's warnings, every drop among them, and drops the rest).
"""

from __future__ import annotations

import argparse
import logging
import os

from vapdata.cliutil import (
    CommandError,
    existing_dir,
    non_negative_int,
    positive_float,
    positive_int,
)
from vapmodel.commands.export import add_engine_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vapmodel.rooms import DEFAULT_DEPTH
    from vapmodel.serve import TOKEN_ENV, ServerLimits

    limits = ServerLimits()
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`, or a model folder of `vapmodel export --format hf`")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on; not loopback: --token needed")
    parser.add_argument("--port", type=non_negative_int, default=8765, help="TCP port (0: any free port)")
    parser.add_argument("--token", default=None, help=f"shared secret clients must send (default: ${TOKEN_ENV})")
    parser.add_argument("--max-clients", type=positive_int, default=limits.max_clients)
    parser.add_argument("--max-fps", type=positive_float, default=limits.max_fps, help="frames/s per client (real time: 25)")
    parser.add_argument("--max-pending", type=positive_int, default=limits.max_pending, help="frames waiting per client")
    parser.add_argument("--max-message-kb", type=positive_int, default=limits.max_message_bytes // 1024)
    parser.add_argument("--idle-timeout", type=positive_float, default=limits.idle_timeout_s, help="seconds")
    parser.add_argument("--max-picture-pixels", type=positive_int, default=limits.max_picture_pixels,
                        help="per picture, read from its header before decoding")  # fmt: skip
    parser.add_argument("--max-decode-share", type=positive_float, default=limits.max_decode_share,
                        help="of a worker's time (about a CPU core), per client, for decoding its pictures")  # fmt: skip
    parser.add_argument("--ui", action="store_true", help="also serve the live page at http://HOST:PORT/ (docs/live.md)")
    parser.add_argument("--room-buffer", type=positive_int, default=DEFAULT_DEPTH,
                        help="frames (40 ms each) a two-device room waits for the other device's frame")  # fmt: skip
    parser.add_argument("--workers", type=positive_int, default=None, help="model threads (default: min(clients, CPUs))")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads per model step")
    add_engine_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from vapdata.constants import FRAME_HZ
    from vapmodel.live_page import PageServer, moment_factory
    from vapmodel.serve import TOKEN_ENV, ServerLimits, check_binding, predictor_factory

    if args.quiet:  # -q: errors only elsewhere; a server's drops are warnings worth keeping
        logging.getLogger("vapmodel.serve").setLevel(logging.WARNING)
    token = args.token or os.environ.get(TOKEN_ENV)
    check_binding(args.host, token)
    limits = ServerLimits(args.max_clients, args.max_message_kb * 1024, args.max_fps, ServerLimits.burst_frames,
                          args.max_pending, args.idle_timeout, args.max_picture_pixels,
                          args.max_decode_share)  # fmt: skip
    factory, info = predictor_factory(args.checkpoint, args.weights, args.threads, args.engine, args.providers)
    new_moments, info["moments"] = moment_factory(args.checkpoint, FRAME_HZ)
    server = PageServer(factory, limits, token, args.workers, info, new_moments, ui=args.ui, room_buffer=args.room_buffer)
    try:
        asyncio.run(server.run_forever(args.host, args.port))
    except OSError as error:
        raise CommandError(f"cannot listen on {args.host}:{args.port}: {error.strerror or error}") from None
    finally:
        server.close()
    return 0
