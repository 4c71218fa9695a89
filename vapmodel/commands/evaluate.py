"""`vapmodel evaluate --checkpoint RUN --shards DIR --split test --out FILE.json`.

Causal sliding inference over every session of the split, turn-taking events extracted
once per session, metrics at 0.5 and at thresholds tuned on the validation split,
overall and per language. Writes FILE.json and FILE.md (a markdown table).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, existing_dir, non_negative_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`")
    parser.add_argument("--shards", type=existing_dir, required=True, help="shard directory (with splits.json)")
    parser.add_argument("--split", choices=("train", "val", "test"), default="test")
    parser.add_argument("--fold", type=non_negative_int, default=None, help="fold (default: the run's)")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--no-tune", action="store_true", help="skip the validation-tuned thresholds")
    parser.add_argument("--out", type=Path, default=None, help="JSON report (default RUN/eval_<split>.json)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vapdata.splits import SplitError
    from vapmodel.evaluate import evaluate_run, markdown_table, write_json, write_text

    out = args.out or args.checkpoint / f"eval_{args.split}.json"
    try:
        report = evaluate_run(args.checkpoint, args.shards, args.split, args.fold, args.weights,
                              tune=not args.no_tune, progress=not args.no_progress)  # fmt: skip
    except (SplitError, FileNotFoundError, ValueError) as error:
        raise CommandError(str(error)) from None
    write_json(out, report)
    meta = report["meta"]
    table = markdown_table(report, f"{meta['split']} split, fold {meta['fold']}, {meta['setting']}")
    write_text(out.with_suffix(".md"), table)
    print(table)
    print(f"report: {out} and {out.with_suffix('.md')}")
    return 0
