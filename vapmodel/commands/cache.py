"""`vapmodel cache --shards DIR [--config C] [--set k=v ...] --out CACHE [-j N] [--dtype D]`.

Computes the frozen frontend of the config's backbone (TalkNet's visual frontend,
AV-HuBERT's lip ResNet) once per chunk frame and speaker of every indexed session and
writes it as WebDataset shards; train or evaluate with `--set data.feature_cache=CACHE`.
Re-running resumes: sessions already cached with the same key and shard fingerprints
are skipped. See docs/training.md ("Feature cache").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import (
    add_settings_arguments,
    check_outputs,
    existing_dir,
    positive_int,
    printed_config,
)
from vapmodel.commands.train import check_shards


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=existing_dir, required=True, help="shard directory of `vapdata build`")
    parser.add_argument("--out", type=Path, required=True, metavar="CACHE", help="folder of the feature cache")
    add_settings_arguments(parser, example="backbone.options.checkpoint=PATH", config_help=(
        "the training run's config (packaged name or YAML), with its --set overrides; None: talknet"))
    parser.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default="float16",
                        help="stored precision (float32 for equivalence checks)")
    parser.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                        help="cache only this split of the config's fold and selection (default: every session)")
    parser.add_argument("-j", "--jobs", type=positive_int, default=1, help="sessions computed in parallel processes")
    parser.add_argument("--overwrite", action="store_true", help="replace a cache built for another setup")
    parser.add_argument("--verify", action="store_true",
                        help="compare every cache shard's sha256 with cache.json and compute damaged sessions again")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vapmodel.cache import build_cache
    from vapmodel.config import load_config
    from vapmodel.runs import select_sessions

    config = load_config(args.config, args.overrides)
    if printed_config(args, config):
        return 0
    check_shards(args.shards, need_splits=args.split != "all")
    check_outputs(dirs={"--out": args.out})
    d = config.data
    sessions = None if args.split == "all" else [
        e.id for e in select_sessions(args.shards, args.split, d.fold, d.corpora, d.languages)
    ]
    summary = build_cache(config, args.shards, args.out, args.dtype, args.jobs, args.overwrite,
                          progress=not args.no_progress, sessions=sessions, verify=args.verify)  # fmt: skip
    for problem in summary["damaged"]:
        print(f"damaged: {problem}")
    print(f"cache: {summary['out']} ({summary['computed']} sessions computed, {summary['skipped']} already cached); "
          f"use it with --set data.feature_cache={summary['out']}")  # fmt: skip
    return 0
