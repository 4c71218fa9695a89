"""`vapmodel train --shards DIR [--fold K] [--backbone B] [--config FILE] [--set k=v ...] --out RUN`.

Defaults: fold 0 of DIR/splits.json and the paper's TalkNet config (LoRA r = alpha = 16);
`--config tiny` gives a seconds-per-epoch CPU model for trying the toolkit out.
`--resume RUN` continues a run from its last checkpoint with its own config.
Multi-GPU: `torchrun --nproc_per_node N -m vapmodel.cli train ...`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, comma_list, existing_dir, non_negative_int

BACKBONES = ("talknet", "whisper_flamingo", "cpc_resnet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=existing_dir, help="shard directory of `vapdata build` (with splits.json)")
    parser.add_argument("--out", type=Path, default=Path("runs/mmvap"), help="run directory to create")
    parser.add_argument("--fold", type=non_negative_int, default=None, help="fold of splits.json; None: the config's data.fold (0)")
    parser.add_argument("--backbone", choices=BACKBONES, default=None, help="backbone; None: the config's backbone.name")
    parser.add_argument("--config", default=None, help="packaged config name (tiny, talknet, whisper_flamingo_small, cpc_resnet) or YAML file; None: talknet, the paper's setting")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set train.lr=3e-4 (repeatable)")
    parser.add_argument("--corpus", type=comma_list, default=None, help="train on these corpora only, e.g. noxi,noxij")
    parser.add_argument("--languages", type=comma_list, default=None, help="train on these languages only, e.g. en,de,fr")
    parser.add_argument("--resume", type=existing_dir, default=None, metavar="RUN", help="continue this run directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def selection_overrides(args: argparse.Namespace) -> list[str]:
    """The command-line flags as config overrides (applied after --set, so they win)."""
    extra = []
    if args.fold is not None:
        extra.append(f"data.fold={args.fold}")
    if args.backbone is not None:
        extra.append(f"backbone.name={args.backbone}")
    if args.corpus is not None:
        extra.append(f"data.corpora=[{','.join(args.corpus)}]")
    if args.languages is not None:
        extra.append(f"data.languages=[{','.join(args.languages)}]")
    return extra


def check_shards(shards: Path) -> None:
    if not (shards / "index.jsonl").is_file():
        raise CommandError(f"{shards} has no index.jsonl: build shards first with `vapdata build`")
    if not (shards / "splits.json").is_file():
        raise CommandError(f"{shards} has no splits.json: run `vapdata splits --shards {shards}` first")


def run(args: argparse.Namespace) -> int:
    from vapmodel.config import ConfigError, load_config

    if args.resume is not None:
        config_source, run_dir = args.resume / "config.yaml", args.resume
        if not config_source.is_file():
            raise CommandError(f"{args.resume} is not a run directory (no config.yaml)")
    else:
        config_source, run_dir = args.config, args.out
    try:
        config = load_config(config_source, [*args.overrides, *selection_overrides(args)])
    except ConfigError as error:
        raise CommandError(str(error)) from None
    shards = args.shards or (_recorded_shards(run_dir) if args.resume else None)
    if shards is None:
        raise CommandError("--shards DIR is required (the output folder of `vapdata build`)")
    check_shards(shards)
    if args.resume is None and (run_dir / "config.yaml").exists():
        raise CommandError(f"{run_dir} already holds a run: pass --resume {run_dir} or choose another --out")
    from vapdata.splits import SplitError
    from vapmodel.train import SelectionError, train

    try:
        train(config, shards, run_dir, resume=args.resume is not None, progress=not args.no_progress)
    except (SplitError, SelectionError, FileNotFoundError) as error:
        raise CommandError(str(error)) from None
    print(f"run: {run_dir} (best.safetensors, last.safetensors, config.yaml, logs/)")
    return 0


def _recorded_shards(run_dir: Path) -> Path | None:
    import json

    info = run_dir / "run.json"
    return Path(json.loads(info.read_text())["shards"]) if info.is_file() else None
