"""k-fold cross-validation: train and evaluate every fold, then mean ± std tables.

``CVDIR/fold_K/`` is a normal run directory (plus ``eval_test.json``); a fold whose
evaluation exists is skipped and a fold whose training stopped midway is resumed, so an
interrupted `vapmodel cv` continues fold by fold.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

from vapdata.events import EVENT_TYPES
from vapmodel.config import Config
from vapmodel.evaluate import evaluate_run
from vapmodel.reports import mean_std, summary_table, write_json, write_text
from vapmodel.runs import DONE_FILE, LAST_CHECKPOINT, tool_versions
from vapmodel.train import train

SUMMARY_METRICS = ("accuracy", "f1", "balanced_accuracy")


def fold_dir(out: Path, fold: int) -> Path:
    return Path(out) / f"fold_{fold}"


def run_fold(config: Config, shards: Path, out: Path, fold: int, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) and evaluate one fold; returns its test report."""
    run_dir = fold_dir(out, fold)
    report_path = run_dir / "eval_test.json"
    if report_path.is_file():
        return json.loads(report_path.read_text())
    config = copy.deepcopy(config)
    config.data.fold = fold
    if not (run_dir / DONE_FILE).is_file():
        resume = (run_dir / LAST_CHECKPOINT).is_file()
        train(config, shards, run_dir, resume=resume, progress=progress)
    report = evaluate_run(run_dir, shards, "test", fold, progress=progress)
    write_json(report_path, report)
    return report


def summarise(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Per event type and language (plus "all"): mean ± std over folds of each metric, fixed,
    tuned and under the balanced protocol."""
    summary: dict[str, Any] = {}
    for name in EVENT_TYPES:
        languages = sorted({lang for r in reports for lang in r[name]["per_language"]})
        summary[name] = {}
        for lang in ["all", *languages]:
            scores = [r[name] if lang == "all" else r[name]["per_language"].get(lang) for r in reports]
            scores = [s for s in scores if s is not None]
            entry = {m: mean_std([s[m] for s in scores]) for m in SUMMARY_METRICS}
            entry["tuned_f1"] = mean_std([s["tuned"]["f1"] for s in scores if "tuned" in s])
            entry["balanced_f1"] = mean_std([s["balanced"]["f1"] for s in scores if "balanced" in s])
            entry["support"] = int(sum(sum(s["support"]) for s in scores))
            summary[name][lang] = entry
    return summary


def cross_validate(config: Config, shards: Path, out: Path, folds: int, progress: bool = True) -> dict[str, Any]:
    """Every fold, then ``CVDIR/cv.json`` (per-fold reports, summary, metadata) and ``cv.md``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports = [run_fold(config, shards, out, k, progress) for k in range(folds)]
    summary = summarise(reports)
    causal = reports[0]["meta"]["causal"]
    result = {
        "summary": summary,
        "folds": reports,
        "meta": {"folds": folds, "shards": str(Path(shards).resolve()), "backbone": config.backbone.name,
                 "modality": config.model.modality, "causal": causal,
                 "setting": reports[0]["meta"]["setting"], "config": config.to_dict(), "versions": tool_versions()},
    }
    write_json(out / "cv.json", result)
    title = f"{folds}-fold cross-validation, {config.backbone.name}, {result['meta']['setting']} (mean ± std over folds)"
    write_text(out / "cv.md", summary_table(summary, title))
    return result
