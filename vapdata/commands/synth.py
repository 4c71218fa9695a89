"""`vapdata synth --out DIR`: write a synthetic turn-taking corpus in a NoXi layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, non_negative_int, positive_float, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="folder to write the corpus to")
    parser.add_argument(
        "--sessions", type=positive_int, default=4, help="number of sessions (<= 84)"
    )
    parser.add_argument(
        "--minutes", type=positive_float, default=2.0, help="length of each session"
    )
    parser.add_argument(
        "--layout", choices=("A", "B", "C"), default="A",
        help="A: NOVA database, B: MultiMediate release, C: third-party turn-taking layout",
    )  # fmt: skip
    parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    parser.add_argument(
        "--complete", action="store_true",
        help="write every file (by default the last session misses one, as real corpora do)",
    )  # fmt: skip
    parser.add_argument(
        "--overwrite", action="store_true", help="write into a folder that is not empty"
    )


def check_out_dir(out: Path, overwrite: bool) -> None:
    """Refuse to write into a non-empty folder (or over a file) unless asked to."""
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file; give a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise CommandError(f"--out {out} is not empty; choose a new folder or pass --overwrite")


def run(args: argparse.Namespace) -> int:
    from vapdata.synth import MANIFEST_FILE, SynthError, check_request, synthesize_corpus

    try:
        check_request(args.sessions, args.minutes, args.layout)
    except SynthError as error:
        raise CommandError(f"--sessions/--minutes/--layout: {error}") from None
    check_out_dir(args.out, args.overwrite)
    folders = synthesize_corpus(
        args.out, sessions=args.sessions, minutes=args.minutes, layout=args.layout,
        seed=args.seed, drop_file=not args.complete,
    )  # fmt: skip
    print(f"wrote {len(folders)} synthetic sessions (layout {args.layout}) to {args.out}:")
    for folder in folders:
        print(f"  {folder.relative_to(args.out)}")
    print(f"provenance and true events: {args.out / MANIFEST_FILE}")
    print(f"next: vapdata scan noxi --root {args.out}")
    return 0
