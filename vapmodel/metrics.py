"""Scores of zero-shot turn-taking events: per-type binary metrics and threshold tuning.

Predictions are probabilities of the positive class (shift, long, shift-prediction,
backchannel); a sample is predicted positive when ``pred > threshold`` (torchmetrics'
rule). F1 "weighted" is torchmetrics' multiclass weighted F1 over the two classes (the
number VAP papers report); it is computed with torchmetrics itself.

Two protocols (``event_metric_table``): every type at 0.5, and thresholds tuned on a
validation set (grid 0.01–0.99, maximising weighted F1) for every type but S/H, which
stays at 0.5 as in the 2022 VAP paper.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torchmetrics.functional.classification import (
    multiclass_accuracy,
    multiclass_f1_score,
    multiclass_precision,
    multiclass_recall,
)

from vapdata.events import EventSamples

THRESHOLD_GRID = tuple(round(0.01 * k, 2) for k in range(1, 100))
FIXED_THRESHOLD = 0.5
UNTUNED_TYPES = ("shift_hold",)  # kept at 0.5 in the tuned protocol


def binary_metrics(
    preds: Sequence[float] | np.ndarray,
    labels: Sequence[int] | np.ndarray,
    threshold: float = FIXED_THRESHOLD,
) -> dict:
    """Accuracy, per-class accuracy, weighted and macro F1, balanced accuracy and support.

    Per-class accuracy is the recall of that class (label 0 first); balanced accuracy is
    their mean. Empty input gives NaN scores with support [0, 0].
    """
    labels_t, support, decided = _labels_and_decisions(preds, labels, threshold)
    if decided is None:
        nan = float("nan")
        return _metric_dict(threshold, nan, [nan, nan], nan, nan, nan, support)
    per_class = multiclass_recall(decided, labels_t, num_classes=2, average="none")
    per_class = [float(x) if n else float("nan") for x, n in zip(per_class, support)]
    return _metric_dict(
        threshold,
        accuracy=float(multiclass_accuracy(decided, labels_t, num_classes=2, average="micro")),
        per_class_accuracy=per_class,
        f1=weighted_f1(decided, labels_t),
        f1_macro=float(multiclass_f1_score(decided, labels_t, num_classes=2, average="macro")),
        balanced_accuracy=float(np.nanmean(per_class)),
        support=support,
    )


def per_class_metrics(
    preds: Sequence[float] | np.ndarray,
    labels: Sequence[int] | np.ndarray,
    threshold: float,
    names: tuple[str, str],
) -> dict[str, dict]:
    """Precision, recall, F1 and support of each class, named ``names`` (label 0 first).

    A class without samples, or never predicted, has NaN where its score is undefined.
    """
    labels_t, support, decided = _labels_and_decisions(preds, labels, threshold)
    if decided is None:
        return {name: {"precision": float("nan"), "recall": float("nan"), "f1": float("nan"), "support": 0}
                for name in names}  # fmt: skip
    predicted = [int((decided == c).sum()) for c in (0, 1)]
    scores = {kind: fn(decided, labels_t, num_classes=2, average="none").tolist()
              for kind, fn in (("precision", multiclass_precision), ("recall", multiclass_recall),
                               ("f1", multiclass_f1_score))}  # fmt: skip
    result = {}
    for c, name in enumerate(names):
        result[name] = {
            "precision": scores["precision"][c] if predicted[c] else float("nan"),
            "recall": scores["recall"][c] if support[c] else float("nan"),
            "f1": scores["f1"][c] if support[c] or predicted[c] else float("nan"),
            "support": support[c],
        }
    return result


def weighted_f1(decided: torch.Tensor, labels: torch.Tensor) -> float:
    """torchmetrics' multiclass weighted F1 of 0/1 decisions."""
    return float(multiclass_f1_score(decided, labels, num_classes=2, average="weighted"))


def tune_threshold(
    preds: Sequence[float] | np.ndarray,
    labels: Sequence[int] | np.ndarray,
    grid: Sequence[float] = THRESHOLD_GRID,
) -> float:
    """The grid threshold with the highest weighted F1 (the lowest one on ties)."""
    labels_t = torch.as_tensor(np.asarray(labels), dtype=torch.int64)
    if len(labels_t) == 0:
        return FIXED_THRESHOLD
    scores = [weighted_f1(_decide(preds, t), labels_t) for t in grid]
    return float(grid[int(np.argmax(scores))])


def tuned_thresholds(validation: Mapping[str, EventSamples]) -> dict[str, float]:
    """Per-type thresholds tuned on validation samples; S/H kept at 0.5."""
    return {
        name: FIXED_THRESHOLD if name in UNTUNED_TYPES else tune_threshold(*samples)
        for name, samples in validation.items()
    }


def event_metric_table(
    test: Mapping[str, EventSamples],
    validation: Mapping[str, EventSamples] | None = None,
) -> dict[str, dict[str, dict]]:
    """Metrics per event type under the fixed-0.5 protocol and, given validation samples,
    the tuned protocol: ``{"fixed": {type: metrics}, "tuned": {type: metrics}}``."""
    table = {
        "fixed": {name: binary_metrics(*samples, FIXED_THRESHOLD) for name, samples in test.items()}
    }
    if validation is not None:
        thresholds = tuned_thresholds(validation)
        table["tuned"] = {
            name: binary_metrics(*samples, thresholds.get(name, FIXED_THRESHOLD))
            for name, samples in test.items()
        }
    return table


def _labels_and_decisions(
    preds: Sequence[float] | np.ndarray, labels: Sequence[int] | np.ndarray, threshold: float
) -> tuple[torch.Tensor, list[int], torch.Tensor | None]:
    """Labels as a tensor, the support of each class, and the 0/1 decisions (None without samples)."""
    labels_t = torch.as_tensor(np.asarray(labels), dtype=torch.int64)
    support = [int((labels_t == c).sum()) for c in (0, 1)]
    return labels_t, support, _decide(preds, threshold) if len(labels_t) else None


def _decide(preds: Sequence[float] | np.ndarray, threshold: float) -> torch.Tensor:
    return torch.as_tensor(np.asarray(preds) > threshold, dtype=torch.int64)


def _metric_dict(
    threshold: float,
    accuracy: float,
    per_class_accuracy: list[float],
    f1: float,
    f1_macro: float,
    balanced_accuracy: float,
    support: list[int],
) -> dict:
    return {
        "threshold": float(threshold),
        "accuracy": accuracy,
        "per_class_accuracy": per_class_accuracy,
        "f1": f1,
        "f1_macro": f1_macro,
        "balanced_accuracy": balanced_accuracy,
        "support": support,
    }
