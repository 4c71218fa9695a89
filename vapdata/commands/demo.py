"""`vapdata demo [--out DIR]`: synthesise a small corpus, scan it, build shards, make splits.

The whole data side of the toolkit on a machine without a licensed corpus, in minutes:
the same commands a user runs on NoXi (`synth` stands in for the download).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
from pathlib import Path

from vapdata.cliutil import CommandError, non_negative_int, positive_float, positive_int
from vapdata.commands.synth import check_out_dir
from vapdata.constants import INDEX_NAME, SPLITS_NAME

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("vapdata-demo"),
                        help="folder for the corpus, the inventory, the shards and the splits")  # fmt: skip
    parser.add_argument("--sessions", type=positive_int, default=4,
                        help="synthetic sessions (at least 3 for train/val/test splits)")  # fmt: skip
    parser.add_argument(
        "--minutes", type=positive_float, default=1.0, help="length of each session"
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of corpus and splits"
    )
    parser.add_argument("-j", "--jobs", type=positive_int, default=1,
                        help="sessions built in parallel")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="reuse a folder that is not empty")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _step(number: int, text: str) -> None:
    print(f"\n[{number}/4] {text}", flush=True)


def synthesise(args: argparse.Namespace, corpus: Path) -> None:
    from vapdata.synth import MANIFEST_FILE, synthesize_corpus

    folders = synthesize_corpus(
        corpus, sessions=args.sessions, minutes=args.minutes, layout="A", seed=args.seed,
        progress=not args.no_progress,
    )  # fmt: skip
    print(f"{len(folders)} sessions of {args.minutes:g} min in NoXi layout A: {corpus}")
    print(f"true events and cues: {corpus / MANIFEST_FILE}")


def inventory(corpus: Path, out: Path) -> Path:
    from vapdata.corpora.scan import format_table, scan
    from vapdata.fsutil import atomic_write_bytes

    report = scan("noxi", corpus)
    print(format_table(report))
    path = out / "scan.json"
    text = json.dumps(report.to_json(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))
    print(f"inventory: {path}")
    return path


def build(args: argparse.Namespace, corpus: Path, shards: Path) -> bool:
    from vapdata.build import BuildConfig, build_corpus
    from vapdata.commands.build import summary_text
    from vapdata.corpora import discover

    provenance = {"command": "vapdata demo", "corpus": "noxi", "root": str(corpus.resolve()),
                  "python": platform.python_version()}  # fmt: skip
    outcome = build_corpus(
        discover("noxi", corpus), shards, BuildConfig(), jobs=args.jobs,
        progress=not args.no_progress, provenance=provenance,
    )  # fmt: skip
    print(summary_text(outcome))
    return outcome.ok


def splits(args: argparse.Namespace, shards: Path) -> Path:
    from vapdata.splits import (
        SplitError,
        file_provenance,
        make_splits,
        sessions_from_index,
        split_table,
        write_splits,
    )

    try:
        sessions = sessions_from_index(shards)
        made = make_splits(sessions, 1, args.seed, file_provenance("index", shards / INDEX_NAME))
    except SplitError as error:
        raise CommandError(f"splits: {error}") from None
    path = write_splits(shards / SPLITS_NAME, made)
    for warning in made["warnings"]:
        log.warning("%s", warning)
    print(split_table(made))
    print(f"splits: {path}")
    return path


def run(args: argparse.Namespace) -> int:
    from vapdata.splits import MIN_SESSIONS
    from vapdata.synth import SynthError, check_request

    if args.sessions < MIN_SESSIONS:
        raise CommandError(f"--sessions {args.sessions}: splits need at least {MIN_SESSIONS}")
    try:
        check_request(args.sessions, args.minutes, "A")
    except SynthError as error:
        raise CommandError(f"--sessions/--minutes: {error}") from None
    check_out_dir(args.out, args.overwrite)
    corpus, shards = args.out / "corpus", args.out / "shards"
    _step(1, "vapdata synth: a synthetic NoXi-layout corpus")
    synthesise(args, corpus)
    _step(2, f"vapdata scan noxi --root {corpus}")
    inventory(corpus, args.out)
    _step(3, f"vapdata build noxi --root {corpus} --out {shards}")
    built = build(args, corpus, shards)
    _step(4, f"vapdata splits --shards {shards}")
    splits(args, shards)
    print(f"\ndone: corpus {corpus}, inventory {args.out / 'scan.json'}, shards {shards}")
    print(f"next: vapdata verify {shards}; vapdata inspect --help")
    return 0 if built else 1
