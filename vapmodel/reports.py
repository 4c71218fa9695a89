"""Writing evaluation and cross-validation reports: JSON files, markdown tables, figures,
and the paper's tables.

The numbers come from :mod:`vapmodel.evaluate` and :mod:`vapmodel.cv`; this module only
aggregates folds (mean ± std) and formats and writes them (atomically, through
:mod:`vapdata.fsutil`; NaN becomes null). :func:`paper_table` builds Table I (language ×
backbone), Table II (corpus subset × backbone) and Table IV (EDR: Hold / Shift / S-pred)
from `vapmodel cv` outputs or evaluation reports, in markdown or LaTeX, with the protocol
in the caption.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vapdata.errors import InputError
from vapdata.events import EVENT_TYPES
from vapdata.fsutil import atomic_write_bytes
from vapmodel.backbone_names import CAUSAL_TRAINING

MISSING = "–"  # a cell without a number (no events of that type)
SUMMARY_COLUMNS = ("accuracy", "f1", "balanced_accuracy", "tuned_f1", "balanced_f1")  # fold statistics of cv.summarise


def write_json(path: Path, data: dict) -> None:
    """Atomic JSON write (NaN written as null)."""
    # imported here: the CLI imports this module to build its parser, and vapmodel.runs imports torch
    from vapmodel.runs import write_json_file

    write_json_file(path, nan_to_none(data))


def write_text(path: Path, text: str) -> None:
    """Atomic text write."""
    atomic_write_bytes(path, text.encode())


def write_png(figure: Any, path: Path, dpi: int = 100) -> None:
    """A matplotlib figure as an atomic PNG write; the figure is closed."""
    import matplotlib.pyplot as plt

    png = io.BytesIO()
    figure.tight_layout()
    figure.savefig(png, format="png", dpi=dpi)
    plt.close(figure)
    atomic_write_bytes(path, png.getvalue())


def nan_to_none(value: Any) -> Any:
    """The same structure with every float NaN replaced by None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [nan_to_none(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def markdown_table(report: dict[str, Any], title: str = "Turn-taking events") -> str:
    """An evaluation report as a markdown table: one row per event type and language, every
    event (support, accuracy, F1, balanced accuracy, tuned F1) then the balanced protocol."""
    lines = [f"### {title}", "",
             "| event | language | support | accuracy | F1 | balanced acc. | tuned thr. | tuned F1 "
             "| bal. support | bal. accuracy | bal. F1 | bal. tuned F1 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name in EVENT_TYPES:
        entry = report[name]
        for lang, scores in [("all", entry), *entry.get("per_language", {}).items()]:
            tuned, balanced = scores.get("tuned", {}), scores.get("balanced", {})
            lines.append(
                f"| {name} | {lang} | {sum(scores['support'])} | {fmt(scores['accuracy'])} | "
                f"{fmt(scores['f1'])} | {fmt(scores['balanced_accuracy'])} | "
                f"{fmt(tuned.get('threshold'))} | {fmt(tuned.get('f1'))} | "
                f"{sum(balanced.get('support', []))} | {fmt(balanced.get('accuracy'))} | "
                f"{fmt(balanced.get('f1'))} | {fmt(balanced.get('tuned', {}).get('f1'))} |"
            )
    return "\n".join(lines) + "\n"


def summary_table(summary: dict[str, Any], title: str) -> str:
    """A cross-validation summary as markdown: one row per event type and language, mean ± std."""
    lines = [f"### {title}", "", "| event | language | support | accuracy | F1 | balanced acc. | tuned F1 | bal. F1 | folds |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in EVENT_TYPES:
        for lang, entry in summary[name].items():
            cells = [plus_minus(entry[m]) for m in SUMMARY_COLUMNS]
            lines.append(f"| {name} | {lang} | {entry['support']} | {' | '.join(cells)} | {entry['f1']['n']} |")
    return "\n".join(lines) + "\n"


def fmt(value: float | None) -> str:
    """A score with three decimals, or a dash when there is none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    return f"{value:.3f}"


def plus_minus(stat: dict[str, float]) -> str:
    """``mean ± std`` of a fold statistic, ``mean (n=1)`` from one fold, a dash from none."""
    if stat["mean"] is None or math.isnan(stat["mean"]):
        return MISSING
    if stat.get("n") == 1:
        return f"{stat['mean']:.3f} (n=1)"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def mean_std(values: list[float | None]) -> dict[str, float | int]:
    """Mean and sample standard deviation of the finite values (NaN when none)."""
    finite = [v for v in values if v is not None and not math.isnan(v)]
    if not finite:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0
    return {"mean": float(np.mean(finite)), "std": std, "n": len(finite)}


# --- the paper's tables ---------------------------------------------------------------------

TABLES = {"languages": "Table I", "corpora": "Table II", "edr": "Table IV"}
FORMATS = ("md", "latex")
CV_FILE = "cv.json"
EVENT_LABELS = {"shift_hold": "S/H", "short_long": "S/L", "shift_prediction": "S-pred",
                "backchannel_prediction": "BC-pred"}  # fmt: skip


class ReportError(InputError, ValueError):
    """A report input that is not a `vapmodel cv` output or an evaluation report."""


@dataclass
class Source:
    """The fold reports of one `vapmodel cv` output (or of one evaluation report)."""

    path: Path
    backbone: str
    corpora: str  # the corpus subset the model was trained on ("all" when unrestricted)
    folds: list[dict[str, Any]]

    @property
    def metas(self) -> list[dict[str, Any]]:
        return [fold["meta"] for fold in self.folds]


def read_source(path: Path) -> Source:
    """A CV_DIR (its cv.json), a cv.json file or an evaluation JSON of `vapmodel evaluate`."""
    path = Path(path)
    file = path / CV_FILE if path.is_dir() else path
    if not file.is_file():
        raise ReportError(f"{path} holds no {CV_FILE}: pass the --out folder of `vapmodel cv` or an evaluation JSON")
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ReportError(f"{file} is not JSON ({error}); rerun the command that wrote it") from None
    folds = data.get("folds") if isinstance(data, dict) and "folds" in data else [data]
    if not folds or not all(isinstance(f, dict) and "meta" in f and "shift_hold" in f for f in folds):
        raise ReportError(f"{file} is neither a cv.json nor an evaluation report of `vapmodel evaluate`")
    meta = data.get("meta", folds[0]["meta"])
    corpora = (meta.get("config") or {}).get("data", {}).get("corpora") or meta.get("selection", {}).get("corpora") or []
    return Source(path, meta.get("backbone", folds[0]["meta"].get("backbone", "?")), ",".join(corpora) or "all", folds)


@dataclass(frozen=True)
class Protocol:
    """Which numbers a table shows: the balanced protocol or every event, fixed or tuned threshold."""

    balanced: bool = True
    tuned: bool = True

    def scores(self, entry: dict[str, Any] | None) -> dict[str, Any] | None:
        """The score block of one event entry under this protocol (None when absent)."""
        if entry is not None and self.balanced:
            entry = entry.get("balanced")
        if entry is not None and self.tuned:
            entry = entry.get("tuned")
        return entry


def fold_values(source: Source, protocol: Protocol, event: str, metric: str,
                language: str | None = None, cls: str | None = None) -> list[float | None]:
    """One number per fold: ``metric`` of ``event`` (of class ``cls``: its F1, or its
    recall for "accuracy"), overall or in one language."""
    values = []
    for fold in source.folds:
        entry = fold[event] if language is None else fold[event].get("per_language", {}).get(language)
        scores = protocol.scores(entry)
        if scores is not None and cls is not None:
            scores = scores.get("per_class", {}).get(cls)
            metric = {"accuracy": "recall"}.get(metric, metric)
        values.append(None if scores is None else scores.get(metric))
    return values


def paper_table(sources: list[Source], table: str, protocol: Protocol, event: str = "shift_prediction",
                fmt: str = "md") -> str:
    """Table I (``languages``), II (``corpora``) or IV (``edr``) from the sources."""
    builders = {"languages": _languages_table, "corpora": _corpora_table, "edr": _edr_table}
    header, rows, what = builders[table](sources, protocol, event)
    caption = f"{TABLES[table]}: {what}; mean ± std over folds. {protocol_caption(sources, protocol)}"
    return render_table(caption, header, rows, fmt)


def _column_labels(sources: list[Source]) -> list[str]:
    """Backbone names, with the corpus subset where two sources share a backbone."""
    backbones = [s.backbone for s in sources]
    return [s.backbone if backbones.count(s.backbone) == 1 else f"{s.backbone} ({s.corpora})" for s in sources]


def _languages_table(sources: list[Source], protocol: Protocol, event: str):
    languages = sorted({lang for s in sources for fold in s.folds for lang in fold[event].get("per_language", {})})
    rows = []
    for language in [*languages, None]:
        cells = [f"{_pm(fold_values(s, protocol, event, 'accuracy', language))} / "
                 f"{_pm(fold_values(s, protocol, event, 'f1', language))}" for s in sources]  # fmt: skip
        rows.append([language or "all", *cells])
    return ["language", *_column_labels(sources)], rows, f"{EVENT_LABELS[event]} Acc / F1 per language and backbone"


def _corpora_table(sources: list[Source], protocol: Protocol, event: str):
    subsets = sorted({s.corpora for s in sources})
    backbones = sorted({s.backbone for s in sources})
    by_key = {(s.corpora, s.backbone): s for s in sources}
    rows = [[subset, *(_pm(fold_values(by_key[subset, b], protocol, event, "f1")) if (subset, b) in by_key else MISSING
                       for b in backbones)] for subset in subsets]  # fmt: skip
    return ["training corpora", *backbones], rows, f"{EVENT_LABELS[event]} F1 per training corpus subset and backbone"


def _edr_table(sources: list[Source], protocol: Protocol, event: str):
    columns = [("shift_hold", "hold"), ("shift_hold", "shift"), ("shift_prediction", None)]
    header = ["model", "Hold Acc", "Hold F1", "Shift Acc", "Shift F1", "S-pred Acc", "S-pred F1"]
    rows = []
    for label, source in zip(_column_labels(sources), sources):
        cells = [_pm(fold_values(source, protocol, name, metric, cls=cls))
                 for name, cls in columns for metric in ("accuracy", "f1")]  # fmt: skip
        rows.append([label, *cells])
    return header, rows, "Hold / Shift (per class of S/H; Acc = recall) and S-pred Acc / F1"


def protocol_caption(sources: list[Source], protocol: Protocol) -> str:
    """The evaluation protocol of the numbers: balancing, threshold, causality, folds."""
    metas = [meta for s in sources for meta in s.metas]
    seeds = sorted({str(m.get("protocols", {}).get("balanced", {}).get("seed")) for m in metas})
    balance = f"balanced protocol (seed {', '.join(seeds)})" if protocol.balanced else "every event (unbalanced)"
    threshold = "thresholds tuned on validation sessions (S/H at 0.5)" if protocol.tuned else "threshold 0.5"
    causal = {bool(m.get("causal")) for m in metas}
    lookaheads = sorted({m.get("lookahead_s", 0.0) for m in metas if not m.get("causal")})
    non_causal = f"non-causal, fixed look-ahead {', '.join(f'{v:g}' for v in lookaheads)} s"
    setting = "causal" if causal == {True} else non_causal if causal == {False} else f"mixed: causal and {non_causal}"
    trainings = sorted({m["training"] for m in metas if m.get("training", CAUSAL_TRAINING) != CAUSAL_TRAINING})
    setting += "".join(f"; {training}" for training in trainings)
    folds = sorted({len(s.folds) for s in sources})
    return f"Protocol: {balance}; {threshold}; {setting} models; {'/'.join(map(str, folds))} fold(s)."


def _pm(values: list[float | None]) -> str:
    return plus_minus(mean_std(values))


def latex_text(text: str) -> str:
    """Plain text as LaTeX: special characters escaped, ± and dashes as LaTeX writes them."""
    escaped = text.translate(str.maketrans({"&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#"}))
    return escaped.replace("±", r"$\pm$").replace("–", "--")


def render_table(caption: str, header: list[str], rows: list[list[str]], fmt: str) -> str:
    """A table as markdown (caption above) or a LaTeX table environment."""
    if fmt == "latex":

        def line(cells: list[str]) -> str:
            return " & ".join(latex_text(c) for c in cells) + r" \\"

        body = [r"\begin{table}[t]", r"\centering", rf"\caption{{{latex_text(caption)}}}",
                rf"\begin{{tabular}}{{l{'c' * (len(header) - 1)}}}", r"\toprule", line(header), r"\midrule",
                *(line(row) for row in rows), r"\bottomrule", r"\end{tabular}", r"\end{table}"]  # fmt: skip
        return "\n".join(body) + "\n"
    lines = [f"**{caption}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"
