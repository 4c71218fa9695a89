"""Session-level evaluation: causal sliding inference over whole sessions, events, metrics.

Each session is read chunk by chunk (never all its video at once). Every frame is
predicted exactly once, by a window that ends at that frame and holds up to
``data.context_s`` of its past (``eval.step_s`` frames are predicted per window, so a
frame sees at least context − step seconds). Chunk ``k`` predicts the frames from
``start_k + context`` (0 for the first chunk) up to where chunk ``k + 1`` takes over.
Events are extracted once per session on its full VA, and scored as
``vapmodel.metrics`` does, overall and per language, at 0.5 and at thresholds tuned on
the validation split.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vapdata.index import IndexEntry
from vapdata.shards import Chunk, iter_shard_chunks
from vapmodel.backbones.base import SAMPLES_PER_FRAME
from vapmodel.data import audio_channels_first
from vapmodel.events import EventSamples, event_samples, extract_events
from vapmodel.metrics import FIXED_THRESHOLD, binary_metrics, tuned_thresholds
from vapmodel.model import MMVAP
from vapmodel.objective import p_now_p_future

EVENT_TYPES = ("shift_hold", "short_long", "shift_prediction", "backchannel_prediction")
REPORTED = ("accuracy", "f1", "balanced_accuracy", "support")


@dataclass
class SessionOutput:
    """Per-frame model output and VA of one whole session."""

    session: str
    language: str | None
    va: np.ndarray  # (N, 2) uint8
    p_now: np.ndarray  # (N, 2)
    p_future: np.ndarray  # (N, 2)


def prediction_windows(first: int, end: int, context: int, step: int) -> list[tuple[int, int, int]]:
    """(window start, window end, first predicted frame) covering frames [first, end) once.

    A window predicts its last frames; from frame 0 the first window predicts everything
    up to ``context`` frames at once (there is no earlier past to wait for).
    """
    windows = []
    position = first
    while position < end:
        stop = min(context if position == 0 else position + step, end)
        windows.append((max(0, stop - context), stop, position))
        position = stop
    return windows


def chunk_targets(chunks: list[Chunk], context: int) -> list[tuple[int, int]]:
    """Session frames [first, end) each chunk predicts (see the module docstring)."""
    firsts = [0] + [c.start_frame + context for c in chunks[1:]]
    ends = firsts[1:] + [chunks[-1].start_frame + chunks[-1].n_frames]
    for chunk, end in zip(chunks, ends):
        if end > chunk.start_frame + chunk.n_frames:
            raise ValueError(
                f"{chunk.key}: chunks overlap by less than the {context}-frame context; "
                "rebuild the shards with a longer window or lower data.context_s"
            )
    return list(zip(firsts, ends))


@torch.no_grad()
def predict_session(
    model: MMVAP, chunks: Iterable[Chunk], context: int, step: int, batch_size: int = 16
) -> SessionOutput:
    """Causal sliding inference over one session's chunks (in order)."""
    chunks = sorted(chunks, key=lambda c: c.start_frame)
    n_frames = chunks[-1].start_frame + chunks[-1].n_frames
    va = np.zeros((n_frames, 2), np.uint8)
    p_now = np.zeros((n_frames, 2), np.float32)
    p_future = np.zeros((n_frames, 2), np.float32)
    device = next(model.parameters()).device
    for chunk, (first, end) in zip(chunks, chunk_targets(chunks, context)):
        offset = chunk.start_frame
        va[offset : offset + chunk.n_frames] = chunk.va
        audio = torch.from_numpy(audio_channels_first(chunk.audio))
        faces = torch.from_numpy(np.ascontiguousarray(chunk.faces))
        windows = prediction_windows(first - offset, end - offset, context, step)
        for group in _same_length_batches(windows, batch_size):
            batch_audio = torch.stack([audio[:, s * SAMPLES_PER_FRAME : e * SAMPLES_PER_FRAME] for s, e, _ in group])
            batch_faces = torch.stack([faces[:, s:e] for s, e, _ in group])
            out = model.predict(batch_audio.to(device), batch_faces.to(device))
            now, future = p_now_p_future(out.vap_logits.float().softmax(-1))
            for (_, e, p), n, f in zip(group, now.cpu().numpy(), future.cpu().numpy()):
                take = e - p
                p_now[offset + p : offset + e] = n[-take:]
                p_future[offset + p : offset + e] = f[-take:]
    return SessionOutput(chunks[0].meta["session"], chunks[0].meta.get("language"), va, p_now, p_future)


def _same_length_batches(windows: list[tuple[int, int, int]], size: int) -> Iterator[list[tuple[int, int, int]]]:
    group: list[tuple[int, int, int]] = []
    for window in windows:
        if group and (len(group) == size or window[1] - window[0] != group[0][1] - group[0][0]):
            yield group
            group = []
        group.append(window)
    if group:
        yield group


def session_samples(output: SessionOutput, frame_hz: int, seed: int = 0) -> dict[str, EventSamples]:
    """Event samples of one session: events from its full VA, predictions from the model."""
    events = extract_events(output.va, frame_hz)
    return event_samples(events, output.p_now, output.p_future, frame_hz, seed=seed)


def predict_sessions(
    model: MMVAP, shards_dir: Path, entries: list[IndexEntry], context: int, step: int,
    batch_size: int = 16, progress: bool = True,
) -> Iterator[SessionOutput]:
    """:func:`predict_session` for every indexed session, with a progress bar."""
    was_training = model.training
    model.eval()
    try:
        for entry in tqdm(entries, desc="sessions", unit="session", disable=not progress):
            paths = [Path(shards_dir) / s.name for s in entry.shards]
            yield predict_session(model, iter_shard_chunks(paths), context, step, batch_size)
    finally:
        model.train(was_training)


def collect_samples(outputs: Iterable[SessionOutput], frame_hz: int, seed: int = 0) -> dict[str | None, dict[str, list[EventSamples]]]:
    """Event samples grouped by language (key None: every session)."""
    grouped: dict[str | None, dict[str, list[EventSamples]]] = {}
    for output in outputs:
        samples = session_samples(output, frame_hz, seed)
        for key in (None, output.language or "unknown"):
            for name in EVENT_TYPES:
                grouped.setdefault(key, {}).setdefault(name, []).append(samples[name])
    return grouped


def merged(grouped: dict[str, list[EventSamples]]) -> dict[str, EventSamples]:
    return {name: EventSamples.concatenate(parts) for name, parts in grouped.items()}


def metric_report(
    test: dict[str | None, dict[str, list[EventSamples]]],
    thresholds: dict[str, float] | None = None,
) -> dict[str, dict[str, Any]]:
    """One entry per event type: fixed-0.5 metrics, tuned-threshold metrics, per language."""
    report: dict[str, dict[str, Any]] = {}
    overall = merged(test.get(None, {name: [] for name in EVENT_TYPES}))
    languages = sorted(k for k in test if k is not None)
    for name in EVENT_TYPES:
        entry = _scores(overall[name], thresholds, name)
        entry["per_language"] = {lang: _scores(merged(test[lang])[name], thresholds, name) for lang in languages}
        report[name] = entry
    return report


def _scores(samples: EventSamples, thresholds: dict[str, float] | None, name: str) -> dict[str, Any]:
    fixed = binary_metrics(samples.preds, samples.labels, FIXED_THRESHOLD)
    scores = {**{k: fixed[k] for k in REPORTED}, "threshold": FIXED_THRESHOLD,
              "per_class_accuracy": fixed["per_class_accuracy"], "f1_macro": fixed["f1_macro"]}
    if thresholds is not None:
        tuned = binary_metrics(samples.preds, samples.labels, thresholds[name])
        scores["tuned"] = {**{k: tuned[k] for k in REPORTED}, "threshold": thresholds[name]}
    return scores


def tune_on(validation: dict[str | None, dict[str, list[EventSamples]]]) -> dict[str, float]:
    """Thresholds tuned on the validation sessions (all languages together; S/H stays 0.5)."""
    return tuned_thresholds(merged(validation[None]))


def markdown_table(report: dict[str, Any], title: str = "Turn-taking events") -> str:
    """The report as a markdown table: one row per event type and language."""
    lines = [f"### {title}", "", "| event | language | support | accuracy | F1 | balanced acc. | tuned thr. | tuned F1 |",
             "|---|---|---|---|---|---|---|---|"]
    for name in EVENT_TYPES:
        entry = report[name]
        for lang, scores in [("all", entry), *entry.get("per_language", {}).items()]:
            tuned = scores.get("tuned", {})
            lines.append(
                f"| {name} | {lang} | {sum(scores['support'])} | {_fmt(scores['accuracy'])} | "
                f"{_fmt(scores['f1'])} | {_fmt(scores['balanced_accuracy'])} | "
                f"{_fmt(tuned.get('threshold'))} | {_fmt(tuned.get('f1'))} |"
            )
    return "\n".join(lines) + "\n"


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.3f}"


def write_json(path: Path, data: dict) -> None:
    """Atomic JSON write (NaN written as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_nan_to_none(data), indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def write_text(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def evaluate_run(
    run_dir: Path, shards_dir: Path, split: str = "test", fold: int | None = None,
    weights: str = "best", tune: bool = True, progress: bool = True,
) -> dict[str, Any]:
    """Score a trained run on a split: the JSON report (events, per language, provenance)."""
    from vapmodel.train import eval_step_frames, load_run, select_sessions, tool_versions

    model, config, info = load_run(run_dir, weights)
    fold = config.data.fold if fold is None else fold
    d = config.data
    context = int(round(d.context_s * d.frame_hz))
    step = eval_step_frames(config)

    def samples_of(name: str) -> tuple[list[IndexEntry], dict]:
        entries = select_sessions(shards_dir, name, fold, d.corpora, d.languages)
        if not entries:
            raise ValueError(f"no {name} sessions in fold {fold} of {shards_dir}/splits.json for this run's selection")
        outputs = predict_sessions(model, shards_dir, entries, context, step, config.eval.batch_size, progress)
        return entries, collect_samples(outputs, d.frame_hz, config.train.seed)

    test_entries, test = samples_of(split)
    thresholds = tune_on(samples_of("val")[1]) if tune and split != "val" else None
    report: dict[str, Any] = metric_report(test, thresholds)
    report["meta"] = {
        "run": str(Path(run_dir).resolve()), "weights": f"{weights}.safetensors", "shards": str(Path(shards_dir).resolve()),
        "split": split, "fold": fold, "sessions": [e.id for e in test_entries],
        "causal": model.causal,
        "setting": "causal" if model.causal else "non-causal (the paper's setting; outputs at t see the future)",
        "modality": config.model.modality, "backbone": config.backbone.name,
        "thresholds": thresholds or {name: FIXED_THRESHOLD for name in EVENT_TYPES},
        "tuned_on": "val" if thresholds else None,
        "context_s": d.context_s, "step_s": step / d.frame_hz,
        "versions": tool_versions(), "trained": info.get("versions"),
    }
    return report
