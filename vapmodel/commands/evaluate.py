"""`vapmodel evaluate --checkpoint RUN --shards DIR --split test [--corpus C] [--languages L] --out FILE.json`.

Inference over every session of the split (causal, or non-causal with a fixed
look-ahead), turn-taking events extracted once per session, metrics of every event and
of the balanced protocol, at 0.5 and at thresholds tuned on validation sessions, overall,
per class and per language. `--split all` scores every session of other shards
(cross-corpus) without the run's own selection. Writes FILE.json and FILE.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import comma_list, existing_dir, non_negative_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`")
    parser.add_argument("--shards", type=existing_dir, required=True, help="shard directory (with splits.json unless --split all)")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="test",
                        help="all: every session of --shards (cross-corpus; splits.json not needed)")
    parser.add_argument("--corpus", type=comma_list, default=None,
                        help="score these corpora only (default: the run's selection; with --split all: every corpus)")
    parser.add_argument("--languages", type=comma_list, default=None,
                        help="score these languages only (default: the run's selection; with --split all: every language)")
    parser.add_argument("--fold", type=non_negative_int, default=None, help="fold (default: the run's)")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--no-tune", action="store_true", help="skip the validation-tuned thresholds")
    parser.add_argument("--out", type=Path, default=None, help="JSON report (default RUN/eval_<split>.json)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vapmodel.commands.train import check_shards
    from vapmodel.evaluate import evaluate_run
    from vapmodel.reports import markdown_table, write_json, write_text

    check_shards(args.shards, need_splits=args.split != "all")
    out = args.out or args.checkpoint / f"eval_{args.split}.json"
    report = evaluate_run(args.checkpoint, args.shards, args.split, args.fold, args.weights,
                          tune=not args.no_tune, progress=not args.no_progress,
                          corpora=args.corpus, languages=args.languages)  # fmt: skip
    write_json(out, report)
    meta = report["meta"]
    table = markdown_table(report, f"{meta['split']} split, fold {meta['fold']}, {meta['setting']}")
    write_text(out.with_suffix(".md"), table)
    print(table)
    print(f"report: {out} and {out.with_suffix('.md')}")
    from vapmodel.model_folder import EVAL_GLOB, write_model_card

    if out.parent.resolve() == Path(args.checkpoint).resolve() and out.match(EVAL_GLOB):
        print(f"model card: {write_model_card(args.checkpoint)} (with this report's metrics)")
    return 0
