"""`vapdata verify SHARDS`: re-check every shard against the index and decode every sample,
report unfinished builds and sessions of the corpus that were never built."""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import existing_dir
from vapdata.constants import INDEX_NAME


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", type=existing_dir, help=f"shard directory with {INDEX_NAME}")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from vapdata.index import read_index
    from vapdata.verify import never_built, stray_files, unfinished_builds, verify_entry

    entries = read_index(args.shards)
    bad = 0
    for entry in tqdm(entries, desc="verify", unit="session", disable=args.no_progress):
        problems = verify_entry(Path(args.shards), entry)
        bad += bool(problems)
        for problem in problems:
            print(f"FAIL {entry.id}: {problem}")
    unfinished = unfinished_builds(Path(args.shards))
    for build in unfinished:
        print(f"FAIL {build}")
    for warning in stray_files(Path(args.shards), entries) + never_built(Path(args.shards), entries):
        print(f"WARN {warning}")
    shards = sum(len(e.shards) for e in entries)
    samples = sum(e.n_samples for e in entries)
    print(f"{len(entries) - bad}/{len(entries)} sessions ok ({shards} shards, {samples} samples)"
          + (f"; {len(unfinished)} build(s) unfinished" if unfinished else ""))
    return 1 if bad or unfinished else 0
