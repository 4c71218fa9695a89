"""Event metrics: agreement with torchmetrics / hand counts, and threshold tuning."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics.classification import MulticlassF1Score

from vapdata.events import EventSamples
from vapmodel.metrics import (
    THRESHOLD_GRID,
    binary_metrics,
    event_metric_table,
    tune_threshold,
    tuned_thresholds,
)


def random_samples(seed: int, n: int = 400, shift: float = 0.15) -> EventSamples:
    """Noisy predictions whose positives score ``shift`` higher, imbalanced classes."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.3).astype(np.int64)
    preds = np.clip(rng.normal(0.45 + shift * labels, 0.15), 0, 1)
    return EventSamples(preds, labels)


def hand_weighted_f1(decided: np.ndarray, labels: np.ndarray) -> float:
    total = 0.0
    for c in (0, 1):
        tp = np.sum((decided == c) & (labels == c))
        precision = tp / max(np.sum(decided == c), 1)
        recall = tp / max(np.sum(labels == c), 1)
        f1 = 0.0 if tp == 0 else 2 * precision * recall / (precision + recall)
        total += f1 * np.sum(labels == c)
    return total / len(labels)


def test_binary_metrics_match_torchmetrics_and_hand_counts() -> None:
    preds, labels = random_samples(0)
    m = binary_metrics(preds, labels, threshold=0.5)
    decided = (preds > 0.5).astype(np.int64)
    weighted = MulticlassF1Score(num_classes=2, average="weighted")
    expected = float(weighted(torch.from_numpy(decided), torch.from_numpy(labels)))
    assert m["f1"] == pytest.approx(expected, abs=1e-6)
    assert m["f1"] == pytest.approx(hand_weighted_f1(decided, labels), abs=1e-6)
    assert m["accuracy"] == pytest.approx(np.mean(decided == labels))
    recalls = [np.mean(decided[labels == c] == c) for c in (0, 1)]
    assert m["per_class_accuracy"] == pytest.approx(recalls)
    assert m["balanced_accuracy"] == pytest.approx(np.mean(recalls))
    assert m["support"] == [int(np.sum(labels == 0)), int(np.sum(labels == 1))]
    macro = MulticlassF1Score(num_classes=2, average="macro")
    assert m["f1_macro"] == pytest.approx(
        float(macro(torch.from_numpy(decided), torch.from_numpy(labels)))
    )
    assert m["f1_macro"] != pytest.approx(m["f1"])  # imbalanced: weighted differs from macro


def test_threshold_is_strict_and_empty_input_is_nan() -> None:
    m = binary_metrics([0.5, 0.6], [0, 1], threshold=0.5)
    assert m["accuracy"] == 1.0  # 0.5 is not above 0.5
    empty = binary_metrics([], [])
    assert math.isnan(empty["f1"]) and empty["support"] == [0, 0]


def test_tune_threshold_finds_the_grid_maximum() -> None:
    preds, labels = random_samples(1, shift=0.1)
    best = tune_threshold(preds, labels)
    assert best in THRESHOLD_GRID
    scores = {t: binary_metrics(preds, labels, t)["f1"] for t in THRESHOLD_GRID}
    assert scores[best] == pytest.approx(max(scores.values()))
    assert scores[best] > scores[0.5]  # positives sit at ~0.55: 0.5 is not the best here
    # separable data: any threshold between the classes is perfect; the lowest one is chosen
    assert tune_threshold([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 0.2


def test_metric_table_fixed_and_tuned_protocols() -> None:
    names = ("shift_hold", "short_long", "shift_prediction", "backchannel_prediction")
    validation = {name: random_samples(10 + k, shift=0.1) for k, name in enumerate(names)}
    test = {name: random_samples(20 + k, shift=0.1) for k, name in enumerate(names)}
    thresholds = tuned_thresholds(validation)
    assert thresholds["shift_hold"] == 0.5  # S/H stays at 0.5
    assert thresholds["shift_prediction"] == tune_threshold(*validation["shift_prediction"])
    table = event_metric_table(test, validation)
    assert set(table) == {"fixed", "tuned"}
    for name in names:
        assert table["fixed"][name]["threshold"] == 0.5
        assert table["tuned"][name]["threshold"] == thresholds[name]
        assert table["tuned"][name] == binary_metrics(*test[name], thresholds[name])
    assert set(event_metric_table(test)) == {"fixed"}
