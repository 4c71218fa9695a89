"""Audio-only vs video-only vs audio-visual tiny MM-VAP on a synthetic corpus, same budget.

    vapdata demo --out demo --sessions 20 --minutes 2
    python tools/exp_modalities.py --shards demo/shards --out runs/modalities \
        [--modalities audio,av] [--splits test,val] [--set k=v ...]

Each modality trains with the same config, seed, epochs and steps (`model.modality`
blanks the faces for audio-only and silences the audio for video-only), is evaluated on
the chosen splits (default test; val adds the validation sessions, untuned, since the
synthetic test split holds few shifts), and the event metrics are printed side by side
(markdown, also written to OUT/modalities.md). Modalities already trained or evaluated
under OUT are reused, so separate processes can train one modality each. The
synthetic corpus carries visual cues before turn shifts, so audio-visual should beat
audio-only on shift prediction.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vapdata.events import EVENT_TYPES
from vapmodel.config import load_config
from vapmodel.evaluate import evaluate_run
from vapmodel.reports import write_json
from vapmodel.runs import DONE_FILE
from vapmodel.train import train

MODALITIES = ("audio", "video", "av")


def run_modality(modality: str, args: argparse.Namespace) -> dict[str, dict]:
    """Train one modality (or reuse its finished run) and its event report per split."""
    run_dir = args.out / modality
    config = load_config(args.config, [*args.overrides, f"model.modality={modality}"])
    if not (run_dir / DONE_FILE).is_file():
        train(config, args.shards, run_dir, resume=(run_dir / "checkpoints" / "last.ckpt").is_file(),
              progress=not args.no_progress)  # fmt: skip
    return {split: evaluate_split(run_dir, split, args) for split in args.splits}


def evaluate_split(run_dir: Path, split: str, args: argparse.Namespace) -> dict:
    """The run's event report on one split, cached as RUN/eval_<split>.json."""
    report_path = run_dir / f"eval_{split}.json"
    if report_path.is_file():
        return json.loads(report_path.read_text())
    report = evaluate_run(run_dir, args.shards, split, progress=not args.no_progress)
    write_json(report_path, report)
    return report


def table(reports: dict[str, dict]) -> str:
    """Markdown: one column per modality; F1 and balanced accuracy at 0.5 and tuned, supports."""
    lines = ["| event | metric | " + " | ".join(reports) + " |", "|---|---|" + "---|" * len(reports)]
    for name in EVENT_TYPES:
        for label, pick in ROWS:
            cells = [_fmt(pick(r[name])) for r in reports.values()]
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
        support = ["/".join(str(n) for n in r[name]["support"]) for r in reports.values()]
        lines.append(f"| {name} | support (per class) | " + " | ".join(support) + " |")
    return "\n".join(lines) + "\n"


ROWS = (
    ("f1", lambda e: e["f1"]),
    ("balanced_accuracy", lambda e: e["balanced_accuracy"]),
    ("tuned f1", lambda e: e.get("tuned", {}).get("f1")),
    ("tuned balanced_accuracy", lambda e: e.get("tuned", {}).get("balanced_accuracy")),
)


def verdicts(reports: dict[str, dict]) -> list[str]:
    """Audio-visual vs audio-only on shift prediction, one line per metric."""
    lines = []
    for label, pick in ROWS:
        av, audio = (pick(reports[m]["shift_prediction"]) for m in ("av", "audio"))
        if av is None or audio is None:
            continue
        verdict = "audio-visual better" if av > audio else "audio-visual NOT better"
        lines.append(f"shift prediction {label}: audio-visual {_fmt(av)} vs audio-only {_fmt(audio)}: {verdict}")
    return lines


def _fmt(value) -> str:
    return "–" if value is None or value != value else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("runs/modalities"))
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--modalities", default=",".join(MODALITIES), help="subset to run, e.g. audio,av")
    parser.add_argument("--splits", default="test", help="splits to evaluate on, e.g. test,val")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    args.splits = args.splits.split(",")
    chosen = [m for m in MODALITIES if m in args.modalities.split(",")]
    runs = {m: run_modality(m, args) for m in chosen}
    text = ""
    for split in args.splits:
        reports = {m: runs[m][split] for m in chosen}
        text += f"\n### {split} split\n\n" + table(reports)
        if {"av", "audio"} <= set(reports):
            text += "\n" + "\n".join(verdicts(reports)) + "\n"
    (args.out / "modalities.md").write_text(text)
    print(text)

if __name__ == "__main__":
    main()
