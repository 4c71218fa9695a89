"""`vapmodel cv --shards DIR --folds 4 [--backbone B] [--config FILE] [--set k=v] --out CVDIR`.

`--backbone`, `--config` and `--set` combine as in `vapmodel train`.

Trains and evaluates every fold of splits.json (make it with `vapdata splits --folds 4`)
and writes CVDIR/cv.json and CVDIR/cv.md: mean ± std per event and per language.
Resumable: run it again after an interruption and it continues with the unfinished fold.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, existing_dir, positive_int, printed_config
from vapmodel.commands.train import (
    add_config_arguments,
    check_shards,
    load_run_config,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=existing_dir, required=True, help="shard directory with splits.json")
    parser.add_argument("--folds", type=positive_int, default=4, help="number of folds to run (paper: 4)")
    add_config_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("runs/cv"), help="folder for fold_K runs and the tables")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vapdata.splits import load_splits

    config = load_run_config(args, args.config)
    if printed_config(args, config):
        return 0
    check_shards(args.shards)
    available = load_splits(args.shards)["n_folds"]
    if args.folds > available:
        raise CommandError(
            f"splits.json has {available} fold(s), {args.folds} requested: "
            f"run `vapdata splits --shards {args.shards} --folds {args.folds}`"
        )
    from vapmodel.cv import cross_validate

    cross_validate(config, args.shards, args.out, args.folds, progress=not args.no_progress)
    print((args.out / "cv.md").read_text())
    print(f"cross-validation: {args.out / 'cv.json'} and {args.out / 'cv.md'}")
    return 0
