"""Audio-only vs video-only vs audio-visual tiny MM-VAP on a synthetic corpus, same budget.

    vapdata demo --out demo --sessions 12 --minutes 2
    python tools/exp_modalities.py --shards demo/shards --out runs/modalities [--set k=v ...]

Each modality trains with the same config, seed, epochs and steps (`model.modality`
blanks the faces for audio-only and silences the audio for video-only), is evaluated on
the test split, and the event metrics are printed side by side (markdown). The
synthetic corpus carries visual cues before turn shifts, so audio-visual should beat
audio-only on shift prediction.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vapmodel.config import load_config
from vapmodel.evaluate import EVENT_TYPES, evaluate_run, write_json
from vapmodel.train import DONE_FILE, train

MODALITIES = ("audio", "video", "av")


def run_modality(modality: str, args: argparse.Namespace) -> dict:
    run_dir = args.out / modality
    report_path = run_dir / "eval_test.json"
    if report_path.is_file():
        return json.loads(report_path.read_text())
    config = load_config(args.config, [*args.overrides, f"model.modality={modality}"])
    if not (run_dir / DONE_FILE).is_file():
        train(config, args.shards, run_dir, resume=(run_dir / "checkpoints" / "last.ckpt").is_file(),
              progress=not args.no_progress)  # fmt: skip
    report = evaluate_run(run_dir, args.shards, "test", progress=not args.no_progress)
    write_json(report_path, report)
    return report


def table(reports: dict[str, dict]) -> str:
    lines = ["| event | metric | " + " | ".join(reports) + " |", "|---|---|" + "---|" * len(reports)]
    for name in EVENT_TYPES:
        for metric in ("f1", "balanced_accuracy"):
            cells = [_fmt(r[name][metric]) for r in reports.values()]
            lines.append(f"| {name} | {metric} | " + " | ".join(cells) + " |")
        tuned = [_fmt(r[name].get("tuned", {}).get("f1")) for r in reports.values()]
        lines.append(f"| {name} | tuned f1 | " + " | ".join(tuned) + " |")
    support = [str(sum(r["shift_prediction"]["support"])) for r in reports.values()]
    lines.append("| shift_prediction | support | " + " | ".join(support) + " |")
    return "\n".join(lines) + "\n"


def _fmt(value) -> str:
    return "–" if value is None or value != value else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("runs/modalities"))
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--modalities", default=",".join(MODALITIES), help="subset to run, e.g. audio,av")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    chosen = [m for m in MODALITIES if m in args.modalities.split(",")]
    reports = {m: run_modality(m, args) for m in chosen}
    text = table(reports)
    (args.out / "modalities.md").write_text(text)
    print(text)
    if {"av", "audio"} <= set(reports):
        for metric in ("f1", "balanced_accuracy"):
            av, audio = (reports[m]["shift_prediction"][metric] for m in ("av", "audio"))
            verdict = "audio-visual better" if (av or 0) > (audio or 0) else "audio-visual NOT better"
            print(f"shift prediction {metric}: audio-visual {_fmt(av)} vs audio-only {_fmt(audio)}: {verdict}")


if __name__ == "__main__":
    main()
