"""`vapmodel report CV_DIR [CV_DIR ...] --table {languages,corpora,edr} [--format md|latex]`.

The paper's tables from `vapmodel cv` outputs (or evaluation JSONs of `vapmodel evaluate`,
e.g. the cross-corpus EDR scores): Table I (language × backbone, Acc / F1), Table II
(training corpus subset × backbone, F1) and Table IV (Hold / Shift / S-pred Acc / F1),
mean ± std over folds, with the protocol (balanced or not, threshold, causal or not) in
the caption.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.events import EVENT_TYPES
from vapmodel.reports import FORMATS, TABLES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sources", nargs="+", type=Path, metavar="CV_DIR",
                        help="output folder of `vapmodel cv` (its cv.json), or an evaluation JSON")  # fmt: skip
    parser.add_argument("--table", choices=TABLES, required=True,
                        help="languages: Table I; corpora: Table II; edr: Table IV")  # fmt: skip
    parser.add_argument("--format", dest="fmt", choices=FORMATS, default="md")
    parser.add_argument("--protocol", choices=("balanced", "all"), default="balanced",
                        help="balanced: the reference VAP protocol (default); all: every event")  # fmt: skip
    parser.add_argument("--threshold", choices=("tuned", "fixed"), default="tuned",
                        help="tuned on validation sessions (default) or fixed 0.5")  # fmt: skip
    parser.add_argument("--event", choices=EVENT_TYPES, default="shift_prediction",
                        help="event type of Tables I and II (default shift_prediction)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from vapmodel.reports import Protocol, paper_table, read_source

    sources = [read_source(path) for path in args.sources]
    protocol = Protocol(balanced=args.protocol == "balanced", tuned=args.threshold == "tuned")
    print(paper_table(sources, args.table, protocol, args.event, args.fmt), end="")
    return 0
