"""`vapdata scan <corpus> --root DIR [--json FILE]`: inventory a corpus folder."""

from __future__ import annotations

import argparse
import json

from vapdata.cliutil import existing_dir, existing_file
from vapdata.fsutil import atomic_write_bytes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vapdata.corpora import CORPORA

    parser.add_argument("corpus", choices=CORPORA, help="which corpus the folder holds")
    parser.add_argument("--root", type=existing_dir, required=True, help="corpus folder")
    parser.add_argument(
        "--manifest", type=existing_file, default=None,
        help="session manifest (CSV/JSON/YAML); needed for edr and dyadic",
    )  # fmt: skip
    parser.add_argument(
        "--va-scheme", default=None,
        help="NOVA scheme to take VA from (default: voiceactivity)",
    )  # fmt: skip
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the inventory")


def run(args: argparse.Namespace) -> int:
    from vapdata.corpora.scan import format_table, scan

    report = scan(args.corpus, args.root, args.manifest, args.va_scheme)
    print(format_table(report))
    if args.json:
        text = json.dumps(report.to_json(), indent=2, sort_keys=True, ensure_ascii=False)
        atomic_write_bytes(args.json, (text + "\n").encode("utf-8"))
        print(f"inventory written to {args.json}")
    return 0
