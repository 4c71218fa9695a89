"""The paper's tables from cv outputs: the numbers, the protocol caption, markdown and LaTeX."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vapdata.events import EVENT_TYPES
from vapmodel.cli import main
from vapmodel.reports import (
    Protocol,
    ReportError,
    fold_values,
    paper_table,
    read_source,
    write_json,
)


def scores(value: float) -> dict:
    """A score block whose numbers are ``value`` (tuned: + 0.01), per class hold/shift."""
    per_class = {"hold": {"precision": value, "recall": value - 0.1, "f1": value - 0.2, "support": 5},
                 "shift": {"precision": value, "recall": value + 0.1, "f1": value + 0.05, "support": 5}}
    block = {"accuracy": value, "f1": value, "balanced_accuracy": value, "support": [5, 5], "per_class": per_class}
    return {**block, "tuned": {**block, "f1": value + 0.01, "threshold": 0.4}}


def fold_report(value: float, backbone: str, causal: bool = True) -> dict:
    """An evaluation report: every event at ``value``, balanced at ``value - 0.3``; en/fr."""
    def entry(v: float) -> dict:
        return {**scores(v), "balanced": {"seed": 3, **scores(v - 0.3)}}

    report = {name: {**entry(value), "per_language": {"en": entry(value + 0.02), "fr": entry(value - 0.02)}}
              for name in EVENT_TYPES}  # fmt: skip
    report["meta"] = {"backbone": backbone, "causal": causal, "lookahead_s": 0.0 if causal else 0.5,
                      "protocols": {"balanced": {"seed": 3}}, "selection": {"corpora": []}}  # fmt: skip
    return report


def write_cv(folder: Path, backbone: str, values: list[float], corpora: list[str] = (), causal: bool = True) -> Path:
    folds = [fold_report(v, backbone, causal) for v in values]
    meta = {"backbone": backbone, "causal": causal, "config": {"data": {"corpora": list(corpora)}}}
    write_json(folder / "cv.json", {"summary": {}, "folds": folds, "meta": meta})
    return folder


def test_fold_values_follow_the_protocol(tmp_path: Path) -> None:
    source = read_source(write_cv(tmp_path / "cv", "talknet", [0.8, 0.9]))
    assert fold_values(source, Protocol(balanced=False, tuned=False), "shift_prediction", "f1") == [0.8, 0.9]
    balanced_tuned = fold_values(source, Protocol(), "shift_prediction", "f1")
    assert balanced_tuned == pytest.approx([0.51, 0.61])
    hold_acc = fold_values(source, Protocol(False, False), "shift_hold", "accuracy", cls="hold")
    assert hold_acc == pytest.approx([0.7, 0.8])  # per-class accuracy is the class's recall
    assert fold_values(source, Protocol(False, False), "shift_hold", "f1", "fr") == pytest.approx([0.78, 0.88])


def test_languages_table_is_mean_and_std_per_language_and_backbone(tmp_path: Path) -> None:
    sources = [read_source(write_cv(tmp_path / b, b, v)) for b, v in (("talknet", [0.8, 0.9]), ("cpc_resnet", [0.6, 0.6]))]
    table = paper_table(sources, "languages", Protocol(balanced=False, tuned=False))
    assert "| language | talknet | cpc_resnet |" in table
    std = np.std([0.82, 0.92], ddof=1)
    assert f"| en | 0.870 ± {std:.3f} / 0.870 ± {std:.3f} | 0.620 ± 0.000 / 0.620 ± 0.000 |" in table
    assert "| all | 0.850 ± " in table
    assert "Table I" in table and "every event (unbalanced)" in table and "threshold 0.5" in table
    assert "causal models" in table and "2 fold(s)" in table


def test_corpora_and_edr_tables(tmp_path: Path) -> None:
    sources = [read_source(write_cv(tmp_path / "a", "talknet", [0.8], ["noxi"], causal=False)),
               read_source(write_cv(tmp_path / "b", "talknet", [0.7], ["noxi", "noxij"], causal=False))]
    corpora = paper_table(sources, "corpora", Protocol(), fmt="md")
    assert "| noxi | 0.510 (n=1) |" in corpora and "| noxi,noxij | 0.410 (n=1) |" in corpora
    assert "balanced protocol (seed 3)" in corpora and "non-causal, fixed look-ahead 0.5 s" in corpora
    edr = paper_table(sources[:1], "edr", Protocol(balanced=False, tuned=False))
    assert "| model | Hold Acc | Hold F1 | Shift Acc | Shift F1 | S-pred Acc | S-pred F1 |" in edr
    assert "| talknet | 0.700 (n=1) | 0.600 (n=1) | 0.900 (n=1) | 0.850 (n=1) | 0.800 (n=1) | 0.800 (n=1) |" in edr
    latex = paper_table(sources[:1], "edr", Protocol(), fmt="latex")
    assert r"\begin{tabular}{lcccccc}" in latex and r"$\pm$" in latex and r"\caption{Table IV" in latex


def test_report_command_prints_a_table_and_rejects_what_is_not_a_cv_output(tmp_path: Path, capsys) -> None:
    cv = write_cv(tmp_path / "cv", "talknet", [0.8, 0.9])
    evaluation = tmp_path / "edr.json"
    evaluation.write_text(json.dumps(fold_report(0.7, "whisper_flamingo")))
    assert main(["report", str(cv), str(evaluation), "--table", "edr", "--format", "latex"]) == 0
    out = capsys.readouterr().out
    assert "talknet" in out and "whisper\\_flamingo" in out
    assert main(["report", str(tmp_path), "--table", "languages"]) == 2
    assert "holds no cv.json" in capsys.readouterr().err
    with pytest.raises(ReportError, match="neither a cv.json nor an evaluation report"):
        (tmp_path / "bad.json").write_text("{}")
        read_source(tmp_path / "bad.json")
