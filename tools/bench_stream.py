"""Streaming cost per 40 ms frame: latency percentiles, real-time factor, streams per core, memory.

    python tools/bench_stream.py [--configs tiny,talknet=200,cpc_resnet,whisper_flamingo_small=40]
                                 [--engine torch|onnx|int8|torch,int8] [--threads 1[,2]] [--frames 300]
                                 [--minutes 10] [--memory-config tiny] [--streams-per-core] [--quick]

For each packaged config, with RANDOM weights (the cost does not depend on the values):

- ``model``: :meth:`StreamingPredictor.step` on random audio and face crops, after a
  warm-up that fills the context (the attention caches are full, the cost is steady);
  the inter-speaker stage + heads are timed apart with hooks (``in_proj`` to ``va_head``);
- ``tracking``: :meth:`StreamingPredictor.step_frames` on two 1280x720 BGR camera frames
  with a drawn face that moves (Haar detection, live tracking, crops, then the model).

``--engine onnx|int8``: the per-frame frontend of a TalkNet model runs as an exported
engine (:mod:`vapmodel.engine_export`, fp32 or int8 graphs through ONNX Runtime; the
int8 graphs are calibrated on random crops here: speed does not depend on it, accuracy
is what ``vapmodel export`` measures); backbones without an engine (CPC-ResNet,
Whisper-Flamingo) run in torch and say so in the row. ``--threads 1,2``: every row at
each torch / ONNX Runtime thread count (the full TalkNet target at two threads is on
the wall p99: CPU time of the stepping thread misses the helper threads).

Per-frame latency p50/p95/p99/max and the real-time factor (mean cost / 40 ms), in wall
time and in the CPU time of the stepping thread (with one thread all the work runs
there: the cost on a core of its own, which a loaded machine's wall time is not).
``--streams-per-core``: how many real-time streams one process holds on one core: K
streams over one shared model (as ``vapmodel serve`` runs them) stepped in turn, one
frame each per 40 ms of stream, K raised until their CPU time per 40 ms passes 40 ms.
Then resident memory (RSS) after 1 minute and after ``--minutes`` of stream, simulated
frames as fast as possible (``--memory-config``, default the tiny config: every backbone
keeps its stream state with the same bounded primitives). The last lines compare the
full TalkNet numbers with the targets (one thread, with tracking: RTF <= 0.5, p99 <= 30
ms, stage + heads <= 2 ms; p99 <= 20 ms at two threads; memory flat) and say by how much
a target is missed. ``--quick``: fewer frames and a 1.5-minute memory run.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import resource
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vapdata.build.config import BuildConfig
from vapdata.constants import CROP_SIZE, FRAME_HZ, SAMPLES_PER_FRAME
from vapmodel.backbones.talknet import TalkNet
from vapmodel.config import load_config
from vapmodel.model import build_model
from vapmodel.stream import StreamingPredictor, prepare_model

FRAME_MS = 1000.0 / FRAME_HZ
CAMERA = (1280, 720)
TRACKER = BuildConfig(detector="haar", crop="talknet")  # the build's defaults
TARGETS = {"rtf_tracking": 0.5, "p99_ms": 30.0, "stage_ms": 2.0, "p99_two_threads_ms": 20.0, "memory_growth_mb": 5.0}
ENGINES = ("torch", "onnx", "int8")


@dataclass
class Timing:
    """Per-frame milliseconds of one benchmark row, and their summary."""

    label: str
    total_ms: np.ndarray  # wall clock
    cpu_ms: np.ndarray  # CPU time of this thread: what the frame costs a core of its own
    stage_ms: np.ndarray
    frontend_ms: np.ndarray  # CPU time of the per-frame frontend step (empty: the backbone has none)

    def summary(self) -> dict[str, float]:
        p50, p95, p99 = np.percentile(self.total_ms, [50, 95, 99])
        return {
            "p50": p50, "p95": p95, "p99": p99, "max": self.total_ms.max(), "rtf": self.total_ms.mean() / FRAME_MS,
            "cpu_p50": float(np.median(self.cpu_ms)), "cpu_p99": float(np.percentile(self.cpu_ms, 99)),
            "cpu_rtf": self.cpu_ms.mean() / FRAME_MS, "stage": float(np.median(self.stage_ms)),
            "frontend": float(np.median(self.frontend_ms)) if len(self.frontend_ms) else float("nan"),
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


class FrontendTimer:
    """A frontend step (the torch one or an engine's) that records its CPU time per call (an
    engine's includes the trunk layers it runs too: TalkNet's audio encoder)."""

    def __init__(self, predictor: StreamingPredictor) -> None:
        from vapmodel.frontend import frontend_step, has_frontend

        backbone = predictor.model.backbone
        self.inner = predictor.frontend or functools.partial(frontend_step, backbone)
        self.trunk_inputs = getattr(self.inner, "trunk_inputs", ())
        self.active = has_frontend(backbone)
        self.times: list[float] = []

    def __call__(self, inputs, state):
        start = time.thread_time()
        result = self.inner(inputs, state)
        self.times.append((time.thread_time() - start) * 1000.0)
        return result


def random_predictor(config_name: str, engine: str = "torch", threads: int = 1,
                     folder: Path | None = None) -> tuple[StreamingPredictor, str]:
    """A streaming predictor of a packaged config with random weights, and what computes its
    frontend: ``engine`` onnx / int8 exports a TalkNet frontend into ``folder`` first."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no pretrained checkpoint": random weights are the point here
        model = prepare_model(build_model(load_config(config_name)).eval())
    if engine == "torch" or not isinstance(model.backbone, TalkNet):
        return StreamingPredictor(model, build_config=TRACKER), "torch" if engine == "torch" else "torch (no engine)"
    from vapmodel.engine import open_frontend
    from vapmodel.engine_export import random_frames, write_graphs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parts = write_graphs(model, folder, "fp32" if engine == "onnx" else engine, random_frames(64), random_frames(24, seed=1))
    frontend = open_frontend(folder, parts, model.backbone, threads)
    return StreamingPredictor(model, build_config=TRACKER, frontend=frontend), "+".join(p.precision for p in parts)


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


def time_steps(predictors: list[StreamingPredictor], n: int, tracking: bool) -> list[Timing]:
    """Fill each predictor's context untimed (one :meth:`steps` call, then a few single steps,
    which also let the face trackers find the faces), then time ``n`` frames one by one, the
    predictors taking turns frame by frame (side by side: they share whatever load the
    machine has). One :class:`Timing` per predictor."""
    settle = 10
    warmup = predictors[0].context_frames + settle
    audio, faces = random_inputs(warmup + n)
    cameras = camera_frames(64) if tracking else None

    def step(predictor: StreamingPredictor, i: int) -> None:
        if tracking:
            predictor.step_frames(audio[i], (cameras[i % 64], cameras[(i + 32) % 64]))
        else:
            predictor.step(audio[i], faces[i])

    for predictor in predictors:
        predictor.reset()
        predictor.steps(np.concatenate(audio[: warmup - settle], axis=1), faces[: warmup - settle].transpose(1, 0, 2, 3))
        for i in range(warmup - settle, warmup):
            step(predictor, i)
    timers = [StageTimer(predictor.model) for predictor in predictors]
    frontends = [FrontendTimer(predictor) for predictor in predictors]
    for predictor, frontend in zip(predictors, frontends):
        predictor.frontend = frontend if frontend.active else None
    wall, cpu = [[] for _ in predictors], [[] for _ in predictors]
    for i in range(warmup, warmup + n):
        for j, predictor in enumerate(predictors):
            start, start_cpu = time.perf_counter(), time.thread_time()
            step(predictor, i)
            wall[j].append((time.perf_counter() - start) * 1000.0)
            cpu[j].append((time.thread_time() - start_cpu) * 1000.0)
    for timer, predictor, frontend in zip(timers, predictors, frontends):
        timer.remove()
        predictor.frontend = frontend.inner if frontend.active else None
    label = "model + face tracking 1280x720" if tracking else "model step"
    return [Timing(label, np.array(w), np.array(c), np.array(t.times), np.array(f.times))
            for w, c, t, f in zip(wall, cpu, timers, frontends)]  # fmt: skip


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
    predictor, _ = random_predictor(config_name)
    audio, faces = random_inputs(250, seed=1)
    marks = sorted({1.0, minutes} | ({minutes / 2} if minutes > 2 else set())) if minutes > 1 else [minutes]
    rows, frame = [], 0
    for minute in marks:
        while frame < minute * 60 * FRAME_HZ:
            predictor.step(audio[frame % 250], faces[frame % 250])
            frame += 1
        rows.append((minute, rss_mb(), predictor.state_bytes() / 2**20))
    return rows


def streams_per_core(base: StreamingPredictor, rounds: int = 50) -> tuple[int, float, float]:
    """(streams held, CPU ms per 40 ms with them, CPU ms per 40 ms with one more) on one core:
    K streams over ``base``'s model, each warmed to a full context, stepped in turn one frame
    per 40 ms of stream; K starts at what one stream's cost allows, is lowered while K streams
    need more than 40 ms of CPU per 40 ms and then raised until one more would."""
    audio, faces = random_inputs(base.context_frames + rounds, seed=2)

    def cpu_per_round(k: int) -> float:
        streams = [base.new_stream() for _ in range(k)]
        for stream in streams:  # full attention caches: the steady cost
            stream.steps(np.concatenate(audio[: base.context_frames], axis=1), faces[: base.context_frames].transpose(1, 0, 2, 3))
        start = time.thread_time()
        for i in range(base.context_frames, base.context_frames + rounds):
            for stream in streams:
                stream.step(audio[i], faces[i])
        return (time.thread_time() - start) * 1000.0 / rounds

    k = max(1, int(FRAME_MS // cpu_per_round(1)))
    cost = cpu_per_round(k)
    while cost > FRAME_MS and k > 1:  # many streams cost more than one each (caches): step down
        k -= 1
        cost = cpu_per_round(k)
    if cost > FRAME_MS:
        return 0, 0.0, cost
    while True:
        more = cpu_per_round(k + 1)
        if more > FRAME_MS:
            return k, cost, more
        k, cost = k + 1, more


HEADER = ("| config | engine | threads | what | wall p50 ms | p95 | p99 | max | RTF | CPU p50 ms | CPU p99 | CPU RTF "
          "| frontend CPU ms | stage+heads CPU ms |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip


def print_row(config: str, engine: str, threads: int, timing: Timing) -> dict[str, float]:
    s = timing.summary()
    print(f"| {config} | {engine} | {threads} | {timing.label} | {s['p50']:.1f} | {s['p95']:.1f} | {s['p99']:.1f} | "
          f"{s['max']:.1f} | {s['rtf']:.2f} | {s['cpu_p50']:.1f} | {s['cpu_p99']:.1f} | {s['cpu_rtf']:.2f} | "
          f"{s['frontend']:.2f} | {s['stage']:.2f} |")  # fmt: skip
    return s


def check(name: str, value: float, target: float, unit: str) -> str:
    """One target line: met, or missed by how much."""
    if value <= target:
        return f"{name}: {value:.2f}{unit} (target <= {target:g}{unit}: met)"
    return f"{name}: {value:.2f}{unit} (target <= {target:g}{unit}: MISSED by {value - target:.2f}{unit}, x{value / target:.2f})"


def verdicts(rows: dict[int, dict[str, dict]], memory: list | None) -> list[str]:
    """Full TalkNet against the targets (the two-thread p99 when measured; the one-thread ones
    when measured, the CPU-time RTF and p99 with face tracking last)."""
    lines = []
    if memory and len(memory) > 1:
        growth = memory[-1][1] - memory[0][1]
        lines.append(check(f"RSS growth from minute 1 to {memory[-1][0]:g} (memory run)", growth,
                           TARGETS["memory_growth_mb"], " MB"))  # fmt: skip
    if 2 in rows:
        two = rows[2].get("tracking") or rows[2]["model"]
        what = "with face tracking" if "tracking" in rows[2] else "model only"
        lines.append(check(f"p99 per frame {what} at two threads, wall", two["p99"], TARGETS["p99_two_threads_ms"], " ms"))
    if 1 not in rows:
        return lines
    model_row = rows[1]["model"]
    row = rows[1].get("tracking") or model_row
    what = "with face tracking" if "tracking" in rows[1] else "model only"
    lines.append(check("inter-speaker stage + heads (CPU time, median)", model_row["stage"], TARGETS["stage_ms"], " ms"))
    return lines + [
        check(f"RTF {what}, wall", row["rtf"], TARGETS["rtf_tracking"], ""),
        check(f"p99 per frame {what}, wall", row["p99"], TARGETS["p99_ms"], " ms"),
        check(f"RTF {what}, CPU time", row["cpu_rtf"], TARGETS["rtf_tracking"], ""),
        check(f"p99 per frame {what}, CPU time", row["cpu_p99"], TARGETS["p99_ms"], " ms"),
    ]


def exported_engines(config_name: str, engines: list[str]) -> list[str]:
    """The engines to time for a config: only TalkNet has exported ones; the others run in torch
    once (one row, "torch (no engine)" when torch was not asked for)."""
    if load_config(config_name).backbone.name == "talknet":
        return engines
    return ["torch"] if "torch" in engines else engines[:1]


def engine_list(text: str) -> list[str]:
    engines = [part.strip() for part in text.split(",")]
    if not engines or any(engine not in ENGINES for engine in engines):
        raise argparse.ArgumentTypeError(f"engines are {', '.join(ENGINES)} (comma-separated), got {text!r}")
    return engines


def thread_counts(text: str) -> list[int]:
    counts = sorted({int(part) for part in text.split(",")})
    if not counts or counts[0] < 1:
        raise argparse.ArgumentTypeError("thread counts are positive integers, e.g. 1,2")
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="tiny,talknet=200,cpc_resnet=100,whisper_flamingo_small=40",
                        help="packaged configs, each optionally =N timed frames (default --frames)")
    parser.add_argument("--engine", type=engine_list, default=["torch"],
                        help="what computes a TalkNet frontend: torch, onnx, int8, or several side by side (torch,int8)")
    parser.add_argument("--threads", type=thread_counts, default=[1], help="torch / ONNX Runtime threads, e.g. 1,2")
    parser.add_argument("--frames", type=int, default=300, help="timed frames per row")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the memory run")
    parser.add_argument("--memory-config", default="tiny", help="config of the memory run (its state is bounded the same way)")
    parser.add_argument("--no-tracking", action="store_true")
    parser.add_argument("--streams-per-core", action="store_true", help="also measure real-time streams per core (one thread)")
    parser.add_argument("--quick", action="store_true", help="100 frames per row, a 1.5-minute memory run")
    args = parser.parse_args(argv)
    frames, minutes = (100, 1.5) if args.quick else (args.frames, args.minutes)
    torch.set_num_threads(1)
    print(f"# streaming benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__}, engines {','.join(args.engine)}, threads {','.join(map(str, args.threads))}, "
          f"random weights; load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    memory = None
    if minutes > 0:  # first, so that RSS is one model and its stream, not every model of the table
        memory = memory_run(args.memory_config, minutes)
        for minute, rss, state in memory:
            print(f"memory ({args.memory_config}): after {minute:g} min of stream RSS {rss:.0f} MB, stream state {state:.2f} MB")
    print(HEADER)
    results: dict[tuple[str, str], dict[int, dict]] = {}
    capacity = []
    with tempfile.TemporaryDirectory(prefix="bench-engine-") as tmp:
        for item in args.configs.split(","):
            config, _, count = item.partition("=")
            n = int(count) if count else frames
            for threads in args.threads:
                torch.set_num_threads(threads)
                built, engines = [], exported_engines(config, args.engine)
                for asked in engines:
                    folder = Path(tmp) / f"{config}-{threads}-{asked}"
                    folder.mkdir()
                    built.append(random_predictor(config, asked, threads, folder))
                predictors = [predictor for predictor, _ in built]
                for what in ("model", "tracking")[: 1 if args.no_tracking else 2]:
                    for asked, (_, engine), timing in zip(engines, built, time_steps(predictors, n, what == "tracking")):
                        results.setdefault((config, asked), {}).setdefault(threads, {})[what] = print_row(config, engine, threads, timing)
                if args.streams_per_core and threads == 1 and config in ("tiny", "talknet"):
                    capacity += [(config, engine, *streams_per_core(predictor)) for predictor, engine in built]
        torch.set_num_threads(1)
    for config, engine, held, cost, more in capacity:
        print(f"streams per core ({config}, {engine}, model steps with crops): {held} real-time streams "
              f"({cost:.1f} ms CPU per 40 ms; one more needs {more:.1f} ms)")  # fmt: skip
    if not args.no_tracking:
        for name, value in time_pieces(frames):
            print(f"piece: {name}: {value:.2f}")
    for engine in args.engine:  # the last engine's lines come last
        if ("talknet", engine) in results:
            print(f"## full TalkNet against the targets (engine {engine})")
            for line in verdicts(results[("talknet", engine)], memory):
                print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
