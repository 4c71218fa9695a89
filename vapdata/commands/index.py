"""`vapdata index SHARDS`: merge the partial indexes of a ``--part`` build into index.jsonl."""

from __future__ import annotations

import argparse

from vapdata.cliutil import CommandError, existing_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", type=existing_dir, help="shard directory of the --part builds")
    parser.add_argument("--keep-parts", action="store_true",
                        help="keep the index.part-*.jsonl files after merging")


def run(args: argparse.Namespace) -> int:
    from vapdata.index import SessionIndexError, index_path, merge_indexes, partial_indexes

    parts = partial_indexes(args.shards)
    try:
        entries = merge_indexes(args.shards, remove_parts=not args.keep_parts)
    except SessionIndexError as error:
        raise CommandError(f"{error} (run `vapdata build --part i/n` first)") from None
    hours = sum(e.hours for e in entries)
    print(f"merged {len(parts)} partial indexes: {len(entries)} sessions, {hours:.2f} h "
          f"-> {index_path(args.shards)}")
    return 0
