"""Training throughput vs loader throughput (samples/s), side by side.

    python tools/bench_train.py --shards shards/ [--config tiny] [--set k=v ...] [--batches 20]

The loader figure is the WindowStream with its workers (decode, windows, shuffle,
features); the training figure is forward + backward + AdamW step on batches already in
memory, on the chosen device, with the run's precision. If loader < training, the GPU
waits for data: raise data.num_workers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from vapmodel.config import load_config
from vapmodel.data import WindowStream, make_loader
from vapmodel.model import build_model, compute_losses, count_parameters
from vapmodel.train import RunData, precision_for, shard_urls


def loader_rate(stream: WindowStream, workers: int, batches: int) -> tuple[float, list[dict]]:
    """Samples/s of the loader over ``batches`` batches (after the first, which starts workers)."""
    kept, loader = [], iter(make_loader(stream, workers))
    next(loader)
    start = time.perf_counter()
    for _ in range(batches):
        kept.append(next(loader))
    return sum(len(b["session"]) for b in kept) / (time.perf_counter() - start), kept


def training_rate(model, batches: list[dict], config, device: torch.device) -> float:
    """Samples/s of optimisation steps on in-memory batches (one warm-up step not timed)."""
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=config.train.lr)
    precision = precision_for(config.train.precision)
    dtype = torch.bfloat16 if precision.startswith("bf16") else torch.float16
    moved = [({k: v.to(device) for k, v in b["features"].items()}, b["va"].to(device)) for b in batches]

    def step(features, va) -> None:
        with torch.autocast(device.type, dtype=dtype, enabled=precision.endswith("mixed")):
            loss = compute_losses(model(features), va, model.codec, config.loss)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step(*moved[0])
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for features, va in moved:
        step(features, va)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return sum(len(va) for _, va in moved) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()

    config = load_config(args.config, args.overrides)
    device = torch.device(args.device)
    model = build_model(config).to(device).train()
    data = RunData.from_config(args.shards, config)
    stream = WindowStream(
        shard_urls(args.shards, data.train), data.spec, config.data.batch_size, features_fn=model.input_features,
        batches_per_rank=args.batches + 1, seed=0, swap_prob=config.data.swap_prob, shuffle_size=config.data.shuffle_buffer,
    )
    load, batches = loader_rate(stream, config.data.num_workers, args.batches)
    trained = training_rate(model, batches, config, device)
    result = {
        "config": args.config, "overrides": args.overrides, "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "precision": precision_for(config.train.precision), "batch_size": config.data.batch_size,
        "workers": config.data.num_workers, "threads": torch.get_num_threads(),
        "parameters": count_parameters(model), "loader_samples_per_s": round(load, 2),
        "train_samples_per_s": round(trained, 2), "loader_is_bottleneck": load < trained,
    }
    print("| device | precision | batch | workers | loader samples/s | train samples/s | bottleneck |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {result['device']} | {result['precision']} | {result['batch_size']} | {result['workers']} | "
          f"{load:.1f} | {trained:.1f} | {'loader' if load < trained else 'model'} |")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
