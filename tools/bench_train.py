"""Training throughput from raw inputs and from the frozen-frontend feature cache, side by side.

    python tools/bench_train.py --shards shards/ [--configs talknet,whisper_flamingo_small]
        [--set k=v ...] [--batches 3] [--cache-root DIR] [--json FILE]

For each config it builds the feature cache of the training sessions (timed), then for
raw and cached inputs measures the loader (WindowStream with its workers: decode,
windows, shuffle, features) and the training step (forward + backward + AdamW step on
batches already in memory, the run's precision), in samples/s. The loader should stay
well ahead of the step (loader/step ≥ 3), else the accelerator waits: raise
data.num_workers. The last line is the cached/raw training speed of the first config.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from vapdata.index import IndexEntry
from vapmodel.cache import build_cache, prepared_model, stream_inputs
from vapmodel.config import Config, load_config
from vapmodel.data import WindowStream, make_loader
from vapmodel.model import MMVAP, compute_losses
from vapmodel.train import RunData, precision_for


def loader_rate(stream: WindowStream, workers: int, batches: int) -> tuple[float, list[dict]]:
    """Samples/s of the loader over ``batches`` batches (after the first, which starts workers)."""
    kept, loader = [], iter(make_loader(stream, workers))
    next(loader)
    start = time.perf_counter()
    for _ in range(batches):
        kept.append(next(loader))
    return sum(len(b["session"]) for b in kept) / (time.perf_counter() - start), kept


def training_rate(model: MMVAP, batches: list[dict], config: Config, device: torch.device) -> float:
    """Samples/s of optimisation steps on in-memory batches (one warm-up step not timed)."""
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=config.train.lr)
    precision = precision_for(config.train.precision)
    dtype = torch.bfloat16 if precision.startswith("bf16") else torch.float16
    moved = [({k: v.to(device) for k, v in b["features"].items()}, b["va"].to(device)) for b in batches]

    def step(features: dict[str, torch.Tensor], va: torch.Tensor) -> None:
        with torch.autocast(device.type, dtype=dtype, enabled=precision.endswith("mixed")):
            loss = compute_losses(model(features), va, model.codec, config.loss)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step(*moved[0])
    synchronize(device)
    start = time.perf_counter()
    for features, va in moved[1:]:
        step(features, va)
    synchronize(device)
    return sum(len(va) for _, va in moved[1:]) / (time.perf_counter() - start)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(config: Config, shards: Path, sessions: list[IndexEntry], batches: int, device: torch.device) -> dict[str, float]:
    """Loader and training samples/s of one config's inputs (raw or cached, as the config says)."""
    model = prepared_model(config).to(device).train()
    spec = RunData.from_config(shards, config).spec
    inputs = stream_inputs(model, config, shards, sessions, spec)
    stream = WindowStream(**inputs, batch_size=config.data.batch_size, batches_per_rank=batches + 2, seed=0,
                          swap_prob=config.data.swap_prob, shuffle_size=config.data.shuffle_buffer)  # fmt: skip
    load, kept = loader_rate(stream, config.data.num_workers, batches + 1)
    return {"loader_samples_per_s": load, "train_samples_per_s": training_rate(model, kept, config, device)}


def bench_config(name: str, overrides: list[str], shards: Path, cache_root: Path, batches: int,
                 n_sessions: int, device: torch.device) -> dict:  # fmt: skip
    """Raw and cached rates of one config on its first training sessions, and the time to cache them."""
    config = load_config(name, overrides)
    cache = cache_root / name
    sessions = RunData.from_config(shards, config).train[:n_sessions]
    start = time.perf_counter()
    build_cache(config, shards, cache, "float16", progress=False, sessions=[e.id for e in sessions])
    built_s = time.perf_counter() - start
    raw = measure(config, shards, sessions, batches, device)
    cached = measure(load_config(name, [*overrides, f"data.feature_cache={cache}"]), shards, sessions, batches, device)
    return {"config": name, "sessions": [e.id for e in sessions], "precision": precision_for(config.train.precision), "batch_size": config.data.batch_size,
            "workers": config.data.num_workers, "cache_build_s": built_s, "raw": raw, "cached": cached,
            "cached_over_raw": cached["train_samples_per_s"] / raw["train_samples_per_s"]}  # fmt: skip


def print_table(results: list[dict], device: str) -> None:
    print("| config | device | precision | batch | workers | input | loader samples/s | train samples/s | loader/step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        for kind in ("raw", "cached"):
            rates = r[kind]
            print(f"| {r['config']} | {device} | {r['precision']} | {r['batch_size']} | {r['workers']} | {kind} | "
                  f"{rates['loader_samples_per_s']:.2f} | {rates['train_samples_per_s']:.2f} | "
                  f"{rates['loader_samples_per_s'] / rates['train_samples_per_s']:.1f} |")  # fmt: skip
    for r in results:
        print(f"{r['config']}: cache built in {r['cache_build_s']:.1f} s; "
              f"cached/raw training speed {r['cached_over_raw']:.2f}×")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--configs", default="talknet,whisper_flamingo_small", help="comma-separated; the first gives the last line")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="override for every config")
    parser.add_argument("--batches", type=int, default=3, help="timed batches per measurement")
    parser.add_argument("--sessions", type=int, default=1, help="training sessions read (and cached)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--cache-root", type=Path, default=None, help="keep the caches here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()

    device = torch.device(args.device)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    with tempfile.TemporaryDirectory() as temporary:
        root = args.cache_root or Path(temporary)
        results = [bench_config(name, args.overrides, args.shards, root, args.batches, args.sessions, device)
                   for name in args.configs.split(",")]  # fmt: skip
    print_table(results, device_name)
    if args.json:
        payload = {"device": device_name, "threads": torch.get_num_threads(), "overrides": args.overrides, "results": results}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"cached/raw training speed: {results[0]['cached_over_raw']:.2f}×")


if __name__ == "__main__":
    main()
