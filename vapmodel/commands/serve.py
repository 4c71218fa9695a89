"""`vapmodel serve --checkpoint RUN [--host 127.0.0.1] [--port 8765] [--token SECRET]`.

A WebSocket server that streams the run's model live: 40 ms frames in (stereo PCM16,
optionally face crops or camera frames), one JSON answer per frame out. The protocol,
the limits and the safety rules are in docs/live.md. Connections and drops are logged
(info; ``-q`` keeps warnings only).
"""

from __future__ import annotations

import argparse
import os

from vapdata.cliutil import (
    CommandError,
    existing_dir,
    non_negative_int,
    positive_float,
    positive_int,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vapmodel.serve import TOKEN_ENV, ServerLimits

    limits = ServerLimits()
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on; not loopback: --token needed")
    parser.add_argument("--port", type=non_negative_int, default=8765, help="TCP port (0: any free port)")
    parser.add_argument("--token", default=None, help=f"shared secret clients must send (default: ${TOKEN_ENV})")
    parser.add_argument("--max-clients", type=positive_int, default=limits.max_clients)
    parser.add_argument("--max-fps", type=positive_float, default=limits.max_fps, help="frames/s per client (real time: 25)")
    parser.add_argument("--max-pending", type=positive_int, default=limits.max_pending, help="frames waiting per client")
    parser.add_argument("--max-message-kb", type=positive_int, default=limits.max_message_bytes // 1024)
    parser.add_argument("--idle-timeout", type=positive_float, default=limits.idle_timeout_s, help="seconds")
    parser.add_argument("--workers", type=positive_int, default=None, help="model threads (default: min(clients, CPUs))")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads per model step")


def run(args: argparse.Namespace) -> int:
    import asyncio

    from vapmodel.serve import (
        TOKEN_ENV,
        ServeError,
        ServerLimits,
        StreamServer,
        check_binding,
        predictor_factory,
    )

    token = args.token or os.environ.get(TOKEN_ENV)
    try:
        check_binding(args.host, token)
        limits = ServerLimits(args.max_clients, args.max_message_kb * 1024, args.max_fps, ServerLimits.burst_frames,
                              args.max_pending, args.idle_timeout)  # fmt: skip
        factory, info = predictor_factory(args.checkpoint, args.weights, args.threads)
    except ServeError as error:
        raise CommandError(str(error)) from None
    server = StreamServer(factory, limits, token, args.workers, info)
    try:
        asyncio.run(server.run_forever(args.host, args.port))
    except OSError as error:
        raise CommandError(f"cannot listen on {args.host}:{args.port}: {error.strerror or error}") from None
    finally:
        server.close()
    return 0
