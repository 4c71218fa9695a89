"""`vapdata splits --folds K [--seed S] [--shards DIR] [--scan FILE]`: make splits.json."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vapdata.cliutil import existing_file, non_negative_int, positive_int
from vapdata.constants import INDEX_NAME, SPLITS_NAME

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--folds",
        type=positive_int,
        default=1,
        help="number of folds (1 = the single 80/10/10 split; at most 10)",
    )
    parser.add_argument("--seed", type=non_negative_int, default=0, help="assignment seed")
    parser.add_argument(
        "--shards",
        type=Path,
        default=Path("shards"),
        help="shard directory: its index.jsonl is read, splits.json written there",
    )
    parser.add_argument(
        "--scan",
        type=existing_file,
        default=None,
        metavar="FILE",
        help="take the usable sessions of a `vapdata scan --json` file instead",
    )
    parser.add_argument("--out", type=Path, default=None,
                        help="where to write splits.json (default: in --shards, or beside --scan)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from vapdata.splits import (
        file_provenance,
        make_splits,
        sessions_from_index,
        sessions_from_scan,
        split_table,
        write_splits,
    )

    if args.scan is not None:
        sessions = sessions_from_scan(args.scan)
        source = file_provenance("scan", args.scan)
        default_dir = args.shards if args.shards.is_dir() else args.scan.parent
    else:
        sessions = sessions_from_index(args.shards)
        source = file_provenance("index", args.shards / INDEX_NAME)
        default_dir = args.shards
    splits = make_splits(sessions, args.folds, args.seed, source)
    out = args.out or default_dir / SPLITS_NAME
    write_splits(out, splits)
    for warning in splits["warnings"]:
        log.warning("%s", warning)
    print(split_table(splits))
    print(f"{len(sessions)} sessions, {args.folds} fold(s), seed {args.seed}: written to {out}")
    return 0
