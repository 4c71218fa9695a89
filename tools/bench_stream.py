"""Streaming cost per 40 ms frame on one CPU thread: latency percentiles, real-time factor, memory.

    python tools/bench_stream.py [--configs tiny,talknet=200,whisper_flamingo_small=40] [--frames 300]
                                 [--minutes 10] [--memory-config tiny] [--quick]

For each packaged config, with RANDOM weights (the cost does not depend on the values):

- ``model``: :meth:`StreamingPredictor.step` on random audio and face crops, after a
  warm-up that fills the context (the attention caches are full, the cost is steady);
  the inter-speaker stage + heads are timed apart with hooks (``in_proj`` to ``va_head``);
- ``tracking``: :meth:`StreamingPredictor.step_frames` on two 1280x720 BGR camera frames
  with a drawn face that moves (Haar detection, live tracking, crops, then the model).

Per-frame latency p50/p95/p99/max and the real-time factor (mean cost / 40 ms), in wall
time and in the CPU time of the stepping thread (with one torch thread all the work runs
there: the cost on a core of its own, which a loaded machine's wall time is not); then
resident memory (RSS) after 1 minute and after ``--minutes`` of stream, simulated frames
as fast as possible. The memory run uses ``--memory-config`` (default the tiny config: every
backbone keeps its stream state with the same bounded primitives, and 10 minutes of
the full TalkNet would take longer than the rest of the benchmark). The last lines
compare the full TalkNet numbers with the targets (RTF <= 0.5 with tracking, p99 < 40
ms, stage + heads <= 2 ms, memory flat) and say by how much a target is missed. ``--quick``: fewer frames and a 1.5-minute memory run.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from vapdata.constants import CROP_SIZE, FRAME_HZ, SAMPLES_PER_FRAME
from vapmodel.config import load_config
from vapmodel.model import build_model
from vapmodel.stream import StreamingPredictor

FRAME_MS = 1000.0 / FRAME_HZ
CAMERA = (1280, 720)
TRACKER = {"detector": "haar", "crop": "talknet"}  # the build's defaults
TARGETS = {"rtf_tracking": 0.5, "p99_ms": 40.0, "stage_ms": 2.0, "memory_growth_mb": 5.0}


@dataclass
class Timing:
    """Per-frame milliseconds of one benchmark row, and their summary."""

    label: str
    total_ms: np.ndarray  # wall clock
    cpu_ms: np.ndarray  # CPU time of this thread: what the frame costs a core of its own
    stage_ms: np.ndarray

    def summary(self) -> dict[str, float]:
        p50, p95, p99 = np.percentile(self.total_ms, [50, 95, 99])
        return {
            "p50": p50, "p95": p95, "p99": p99, "max": self.total_ms.max(), "rtf": self.total_ms.mean() / FRAME_MS,
            "cpu_p50": float(np.median(self.cpu_ms)), "cpu_p99": float(np.percentile(self.cpu_ms, 99)),
            "cpu_rtf": self.cpu_ms.mean() / FRAME_MS, "stage": float(np.median(self.stage_ms)),
        }  # fmt: skip


class StageTimer:
    """CPU time of the inter-speaker stage and heads of each step: from ``in_proj`` to ``va_head``."""

    def __init__(self, model) -> None:
        self.times: list[float] = []
        self._start = 0.0
        self.hooks = [model.in_proj.register_forward_pre_hook(self._begin), model.va_head.register_forward_hook(self._end)]

    def remove(self) -> None:
        for hook in self.hooks:
            hook.remove()

    def _begin(self, *_) -> None:
        self._start = time.thread_time()

    def _end(self, *_) -> None:
        self.times.append((time.thread_time() - self._start) * 1000.0)


def random_predictor(config_name: str) -> StreamingPredictor:
    """A streaming predictor of a packaged config with random weights."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no pretrained checkpoint": random weights are the point here
        model = build_model(load_config(config_name))
    return StreamingPredictor(model.eval(), build_config=TRACKER)


def random_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Audio (n, 2, 640) float32 and face crops (n, 2, 112, 112) uint8."""
    rng = np.random.default_rng(seed)
    audio = rng.uniform(-0.3, 0.3, (n, 2, SAMPLES_PER_FRAME)).astype(np.float32)
    faces = rng.integers(0, 256, (n, 2, CROP_SIZE, CROP_SIZE), dtype=np.uint8)
    return audio, faces


def camera_frames(n: int) -> list[np.ndarray]:
    """``n`` 1280x720 BGR frames of a drawn face drifting a few pixels per frame."""
    import cv2

    from vapdata.synth.face import FaceRenderer, draw_look

    width, height = CAMERA
    base = cv2.cvtColor(FaceRenderer(draw_look(np.random.default_rng(0)), width, height).base, cv2.COLOR_RGB2BGR)
    frames = []
    for i in range(n):
        shift = np.float32([[1, 0, 20 * np.sin(i / 9)], [0, 1, 8 * np.cos(i / 13)]])
        frames.append(cv2.warpAffine(base, shift, (width, height), borderMode=cv2.BORDER_REPLICATE))
    return frames


def time_steps(predictor: StreamingPredictor, n: int, tracking: bool) -> Timing:
    """Fill the context untimed (one :meth:`steps` call, then a few single steps, which also
    let the face trackers find the faces), then time ``n`` frames one by one."""
    settle = 10
    warmup = predictor.context_frames + settle
    audio, faces = random_inputs(warmup + n)
    cameras = camera_frames(64) if tracking else None

    def step(i: int) -> None:
        if tracking:
            predictor.step_frames(audio[i], (cameras[i % 64], cameras[(i + 32) % 64]))
        else:
            predictor.step(audio[i], faces[i])

    predictor.reset()
    predictor.steps(np.concatenate(audio[: warmup - settle], axis=1), faces[: warmup - settle].transpose(1, 0, 2, 3))
    for i in range(warmup - settle, warmup):
        step(i)
    timer = StageTimer(predictor.model)
    wall, cpu = [], []
    for i in range(warmup, warmup + n):
        start, start_cpu = time.perf_counter(), time.thread_time()
        step(i)
        wall.append((time.perf_counter() - start) * 1000.0)
        cpu.append((time.thread_time() - start_cpu) * 1000.0)
    timer.remove()
    label = "model + face tracking 1280x720" if tracking else "model step"
    return Timing(label, np.array(wall), np.array(cpu), np.array(timer.times))


def time_pieces(n: int) -> list[tuple[str, float]]:
    """Median ms per frame of the non-model stages a served camera frame goes through."""
    from vapdata.faces.live import LiveFaceTracker
    from vapmodel.frames import FrameInput
    from vapmodel.protocol import decode_frame, encode_frame

    cameras = camera_frames(64)
    audio = np.zeros((2, SAMPLES_PER_FRAME), np.float32)
    messages = [encode_frame(i, FrameInput(audio, frames=(cameras[i % 64], cameras[(i + 32) % 64])), ".jpg")
                for i in range(n)]  # fmt: skip
    trackers = [LiveFaceTracker(), LiveFaceTracker()]
    pieces = {"decode message (PCM16 + 2 JPEG 1280x720)": [], "face tracking, 2 cameras (Haar, talknet crop)": []}
    for message in messages:
        start = time.perf_counter()
        _, frame = decode_frame(message)
        middle = time.perf_counter()
        for tracker, picture in zip(trackers, frame.frames):
            tracker.update(picture)
        end = time.perf_counter()
        pieces["decode message (PCM16 + 2 JPEG 1280x720)"].append((middle - start) * 1000.0)
        pieces["face tracking, 2 cameras (Haar, talknet crop)"].append((end - middle) * 1000.0)
    sizes = np.mean([len(m) for m in messages]) / 1024
    return [(f"{name}", float(np.median(ms))) for name, ms in pieces.items()] + [("message size (kB)", sizes)]


def rss_mb() -> float:
    """Resident memory of this process now (Linux /proc), else its peak."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_run(config_name: str, minutes: float) -> list[tuple[float, float, float]]:
    """(minute, RSS MB, stream state MB) at minute 1, half-way and at ``minutes``; frames as fast as possible."""
    predictor = random_predictor(config_name)
    audio, faces = random_inputs(250, seed=1)
    marks = sorted({1.0, minutes} | ({minutes / 2} if minutes > 2 else set())) if minutes > 1 else [minutes]
    rows, frame = [], 0
    for minute in marks:
        while frame < minute * 60 * FRAME_HZ:
            predictor.step(audio[frame % 250], faces[frame % 250])
            frame += 1
        rows.append((minute, rss_mb(), predictor.state_bytes() / 2**20))
    return rows


HEADER = ("| config | what | wall p50 ms | p95 | p99 | max | RTF | CPU p50 ms | CPU p99 | CPU RTF | stage+heads CPU ms |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip


def print_row(config: str, timing: Timing) -> dict[str, float]:
    s = timing.summary()
    print(f"| {config} | {timing.label} | {s['p50']:.1f} | {s['p95']:.1f} | {s['p99']:.1f} | {s['max']:.1f} | "
          f"{s['rtf']:.2f} | {s['cpu_p50']:.1f} | {s['cpu_p99']:.1f} | {s['cpu_rtf']:.2f} | {s['stage']:.2f} |")  # fmt: skip
    return s


def verdicts(model_row: dict, tracking_row: dict | None, memory: list | None) -> list[str]:
    """Full TalkNet against the targets: met, or missed by how much."""

    def check(name: str, value: float, target: float, unit: str) -> str:
        if value <= target:
            return f"{name}: {value:.2f}{unit} (target <= {target:g}{unit}: met)"
        return f"{name}: {value:.2f}{unit} (target <= {target:g}{unit}: MISSED by {value - target:.2f}{unit}, x{value / target:.2f})"

    row = tracking_row or model_row
    what = "with face tracking" if tracking_row else "model only"
    lines = [
        check(f"RTF {what}, wall", row["rtf"], TARGETS["rtf_tracking"], ""),
        check(f"RTF {what}, CPU time", row["cpu_rtf"], TARGETS["rtf_tracking"], ""),
        check(f"p99 per frame {what}, wall", row["p99"], TARGETS["p99_ms"], " ms"),
        check(f"p99 per frame {what}, CPU time", row["cpu_p99"], TARGETS["p99_ms"], " ms"),
        check("inter-speaker stage + heads (CPU time, median)", model_row["stage"], TARGETS["stage_ms"], " ms"),
    ]
    if memory and len(memory) > 1:
        growth = memory[-1][1] - memory[0][1]
        lines.append(check(f"RSS growth from minute 1 to {memory[-1][0]:g} (memory run)", growth,
                           TARGETS["memory_growth_mb"], " MB"))  # fmt: skip
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="tiny,talknet=200,whisper_flamingo_small=40",
                        help="packaged configs, each optionally =N timed frames (default --frames)")
    parser.add_argument("--frames", type=int, default=300, help="timed frames per row")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the memory run")
    parser.add_argument("--memory-config", default="tiny", help="config of the memory run (its state is bounded the same way)")
    parser.add_argument("--no-tracking", action="store_true")
    parser.add_argument("--quick", action="store_true", help="100 frames per row, a 1.5-minute memory run")
    args = parser.parse_args(argv)
    frames, minutes = (100, 1.5) if args.quick else (args.frames, args.minutes)
    torch.set_num_threads(1)
    print(f"# streaming benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__}, 1 thread, random weights; load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    memory = None
    if minutes > 0:  # first, so that RSS is one model and its stream, not every model of the table
        memory = memory_run(args.memory_config, minutes)
        for minute, rss, state in memory:
            print(f"memory ({args.memory_config}): after {minute:g} min of stream RSS {rss:.0f} MB, stream state {state:.2f} MB")
    print(HEADER)
    results = {}
    for item in args.configs.split(","):
        config, _, count = item.partition("=")
        n = int(count) if count else frames
        predictor = random_predictor(config)
        results[config] = {"model": print_row(config, time_steps(predictor, n, tracking=False))}
        if not args.no_tracking:
            results[config]["tracking"] = print_row(config, time_steps(predictor, n, tracking=True))
    if not args.no_tracking:
        for name, value in time_pieces(frames):
            print(f"piece: {name}: {value:.2f}")
    if "talknet" in results:
        print("## full TalkNet against the targets")
        for line in verdicts(results["talknet"]["model"], results["talknet"].get("tracking"), memory):
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
