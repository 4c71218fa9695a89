"""Evaluation speed: each frame once (one forward per chunk) vs window recompute, side by side.

    python tools/bench_eval.py --shards shards/ [--config tiny] [--set k=v ...] [--sessions 1]
        [--split test] [--json FILE]

Runs both session inference paths of `vapmodel evaluate` on the same sessions with the
same (randomly initialised, seeded) causal model: the window path
(vapmodel.evaluate.predict_session: a ``data.context_s`` window every ``eval.step_s``)
and the chunk path (vapmodel.inference.predict_session_once). It prints session-seconds
per second of each, the largest difference of their p_now / p_future (zero, up to float
rounding, when the model's receptive field fits in ``context − step``; larger when the
model reaches further back, as the chunk path then sees more of the past) and, as the
last line, the speed ratio.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from vapmodel.cache import prepared_model
from vapmodel.config import load_config
from vapmodel.evaluate import WindowPlan, predict_session
from vapmodel.inference import predict_session_once, session_chunks
from vapmodel.runs import select_sessions


def timed(function, *args, **kwargs) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, result) of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function(*args, **kwargs)
    return time.perf_counter() - wall, time.process_time() - cpu, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--split", default="test")
    parser.add_argument("--sessions", type=int, default=1, help="first N sessions of the split")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    config = load_config(args.config, args.overrides)
    model = prepared_model(config).to(args.device)
    if not model.causal:
        parser.error("the chunk path is for causal models (non-causal ones are scored with a fixed look-ahead)")
    plan = WindowPlan.for_model(model, config)
    entries = select_sessions(args.shards, args.split, config.data.fold, config.data.corpora,
                              config.data.languages)[: args.sessions]  # fmt: skip
    seconds = {"window": 0.0, "chunk": 0.0}
    cpu_seconds = {"window": 0.0, "chunk": 0.0}
    difference = 0.0
    with torch.no_grad():
        for entry in entries:
            chunks = list(session_chunks(args.shards, entry))
            window_s, window_cpu, windows = timed(predict_session, model, chunks, plan, config.eval.batch_size)
            chunk_s, chunk_cpu, once = timed(predict_session_once, model, chunks, plan.context)
            seconds["window"] += window_s
            seconds["chunk"] += chunk_s
            cpu_seconds["window"] += window_cpu
            cpu_seconds["chunk"] += chunk_cpu
            difference = max(difference, float(np.abs(once.p_now - windows.p_now).max()),
                             float(np.abs(once.p_future - windows.p_future).max()))  # fmt: skip
    audio_s = sum(e.n_frames for e in entries) / config.data.frame_hz
    rates = {path: audio_s / spent for path, spent in seconds.items()}
    print(f"config {args.config} {' '.join(args.overrides)}; {len(entries)} session(s), {audio_s:.0f} s; "
          f"window {config.data.context_s:g} s every {config.eval.step_s:g} s; device {args.device}, "
          f"{torch.get_num_threads()} threads")  # fmt: skip
    print("| path | wall s | CPU s | session-seconds / s (wall) |")
    print("|---|---|---|---|")
    print(f"| window recompute | {seconds['window']:.1f} | {cpu_seconds['window']:.1f} | {rates['window']:.2f} |")
    print(f"| each frame once (per chunk) | {seconds['chunk']:.1f} | {cpu_seconds['chunk']:.1f} | {rates['chunk']:.2f} |")
    print(f"CPU-time ratio: {cpu_seconds['window'] / cpu_seconds['chunk']:.2f}×")
    print(f"largest |Δp| between the paths: {difference:.2e}")
    if args.json:
        args.json.write_text(json.dumps({"config": args.config, "overrides": args.overrides, "audio_s": audio_s,
                                         "seconds": seconds, "cpu_seconds": cpu_seconds, "max_abs_difference": difference}, indent=2) + "\n")
    print(f"incremental/window-recompute evaluation speed: {rates['chunk'] / rates['window']:.2f}×")


if __name__ == "__main__":
    main()
