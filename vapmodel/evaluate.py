"""Session-level evaluation: inference over whole sessions, events, two protocols, metrics.

Inference predicts every frame of a session exactly once, chunk by chunk (never all its
video at once). A causal model runs each chunk once (:mod:`vapmodel.inference`); the
window path here does the same with windows of ``data.context_s`` that end at the frames
they predict (``eval.step_s`` of frames per window). A non-causal model is scored with one
fixed look-ahead: frame t is predicted by its own window, which ends ``eval.lookahead_s``
after t, so every frame sees the same future (only a session's last ``lookahead_s``, which
holds no scored event, sees less).

Events are extracted once per session on its full VA and scored under two protocols:
``all`` (every event frame) and ``balanced`` (the reference VAP protocol: holds
subsampled to the number of shifts, hold-predictions to shift-predictions, BC-prediction
negatives drawn to the number of BC-prediction positives; seeded per session from
``eval.balance_seed``). Each gives the binary metrics of :mod:`vapmodel.metrics` and
per-class precision/recall/F1, at 0.5 and at thresholds tuned on validation sessions,
overall and per language.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vapdata.constants import SAMPLES_PER_FRAME
from vapdata.events import EVENT_TYPES, EventSamples, balance_events, event_samples, extract_events
from vapdata.index import IndexEntry
from vapdata.shards import Chunk
from vapmodel.backbone_names import CAUSAL_TRAINING, training_setting
from vapmodel.cache import CacheInfo, run_cache
from vapmodel.config import Config
from vapmodel.data import audio_channels_first
from vapmodel.inference import (
    SessionOutput,
    blank_output,
    chunk_targets,
    predict_sessions,
    predict_sessions_once,
    session_chunks,
)
from vapmodel.metrics import FIXED_THRESHOLD, binary_metrics, per_class_metrics, tuned_thresholds
from vapmodel.model import MMVAP
from vapmodel.objective import p_now_p_future
from vapmodel.runs import (
    RunError,
    RunInfo,
    SelectionError,
    check_shards,
    eval_step_frames,
    load_run,
    select_sessions,
    tool_versions,
)

REPORTED = ("accuracy", "f1", "balanced_accuracy", "support")
PROTOCOLS = ("all", "balanced")
# Class names of each event type, label 0 first (the positive class is label 1).
CLASS_NAMES = {
    "shift_hold": ("hold", "shift"),
    "short_long": ("short", "long"),
    "shift_prediction": ("hold", "shift"),
    "backchannel_prediction": ("negative", "backchannel"),
}
Window = tuple[int, int, int, int]  # window start, window end, first predicted frame, end of predicted frames


# --- inference ----------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowPlan:
    """How the window path cuts a session: window frames, frames predicted per window, and
    the fixed look-ahead of a non-causal model (None: causal, windows end at their frames)."""

    context: int
    step: int
    lookahead: int | None = None

    @classmethod
    def for_model(cls, model: MMVAP, config: Config) -> WindowPlan:
        d = config.data
        context = int(round(d.context_s * d.frame_hz))
        if model.causal:
            return cls(context, eval_step_frames(config))
        return cls(context, 1, int(round(config.eval.lookahead_s * d.frame_hz)))


def prediction_windows(first: int, end: int, plan: WindowPlan, limit: int | None = None) -> list[Window]:
    """Windows predicting frames [first, end) once; ``limit``: the first frame not available.

    Causal: a window predicts its last ``step`` frames, and from frame 0 the first window
    predicts everything up to ``context`` frames at once (there is no earlier past to wait
    for). Look-ahead: a window predicts ``step`` frames and ends ``lookahead`` frames after
    them (clipped at ``limit``).
    """
    limit = end if limit is None else limit
    windows = []
    position = first
    while position < end:
        if plan.lookahead is None:
            last = min(plan.context if position == 0 else position + plan.step, end)
            stop = last
        else:
            last = min(position + plan.step, end)
            stop = min(last + plan.lookahead, limit)
        windows.append((max(0, stop - plan.context), stop, position, last))
        position = last
    return windows


@torch.no_grad()
def predict_session(model: MMVAP, chunks: Iterable[Chunk], plan: WindowPlan, batch_size: int = 16) -> SessionOutput:
    """Sliding-window inference over one session's chunks (in any order)."""
    chunks = sorted(chunks, key=lambda c: c.start_frame)
    output = blank_output(chunks)
    p_now, p_future = output.p_now, output.p_future
    device = next(model.parameters()).device
    for chunk, (first, end) in zip(chunks, chunk_targets(chunks, plan.context, plan.lookahead or 0)):
        offset = chunk.start_frame
        audio = torch.from_numpy(audio_channels_first(chunk.audio))
        faces = torch.from_numpy(np.ascontiguousarray(chunk.faces))
        windows = prediction_windows(first - offset, end - offset, plan, chunk.n_frames)
        for group in _same_length_batches(windows, batch_size):
            batch_audio = torch.stack([audio[:, s * SAMPLES_PER_FRAME : e * SAMPLES_PER_FRAME] for s, e, _, _ in group])
            batch_faces = torch.stack([faces[:, s:e] for s, e, _, _ in group])
            out = model.predict(batch_audio.to(device), batch_faces.to(device))
            now, future = p_now_p_future(out.vap_logits.float().softmax(-1))
            for (s, _, p, q), n, f in zip(group, now.cpu().numpy(), future.cpu().numpy()):
                p_now[offset + p : offset + q] = n[p - s : q - s]
                p_future[offset + p : offset + q] = f[p - s : q - s]
    return output


def _same_length_batches(windows: list[Window], size: int) -> Iterator[list[Window]]:
    group: list[Window] = []
    for window in windows:
        if group and (len(group) == size or window[1] - window[0] != group[0][1] - group[0][0]):
            yield group
            group = []
        group.append(window)
    if group:
        yield group


def session_outputs(
    model: MMVAP, config: Config, shards_dir: Path, entries: list[IndexEntry], cache: Any = None,
    progress: bool = True,
) -> Iterator[SessionOutput]:
    """Per-frame outputs of every session: causal models once per chunk (with the feature
    ``cache`` if given), non-causal ones through fixed-look-ahead windows."""
    plan = WindowPlan.for_model(model, config)
    if plan.lookahead is None:
        yield from predict_sessions_once(model, shards_dir, entries, plan.context, cache, progress)
        return
    yield from predict_sessions(
        model, entries, lambda entry: predict_session(model, session_chunks(shards_dir, entry), plan, config.eval.batch_size),
        progress,
    )


# --- samples under both protocols --------------------------------------------------------


def session_balance_seed(seed: int, session: str) -> int:
    """The balanced protocol's seed for one session (the same for every run and machine)."""
    return zlib.crc32(f"{seed}:{session}".encode())


def session_samples(output: SessionOutput, frame_hz: int, seed: int = 0, balance_seed: int = 0) -> dict[str, dict[str, EventSamples]]:
    """Event samples of one session under both protocols: events from its full VA,
    predictions from the model."""
    events = extract_events(output.va, frame_hz)
    balanced = balance_events(events, session_balance_seed(balance_seed, output.session), frame_hz,
                              n_negatives=len(events["pred_backchannel"]))  # fmt: skip
    return {
        "all": event_samples(events, output.p_now, output.p_future, frame_hz, seed=seed),
        "balanced": event_samples(balanced, output.p_now, output.p_future, frame_hz, seed=seed),
    }


@dataclass
class GroupedSamples:
    """Event samples of many sessions by protocol, language (None: every session) and type."""

    groups: dict[str, dict[str | None, dict[str, list[EventSamples]]]]
    balance_seed: int

    def merged(self, protocol: str, language: str | None = None) -> dict[str, EventSamples]:
        parts = self.groups[protocol].get(language, {})
        return {name: EventSamples.concatenate(parts.get(name, [])) for name in EVENT_TYPES}

    @property
    def languages(self) -> list[str]:
        return sorted(k for k in self.groups["all"] if k is not None)


def collect_samples(
    outputs: Iterable[SessionOutput], frame_hz: int, seed: int = 0, balance_seed: int = 0
) -> GroupedSamples:
    """Event samples of every session, grouped by protocol and language."""
    groups: dict[str, dict[str | None, dict[str, list[EventSamples]]]] = {p: {} for p in PROTOCOLS}
    for output in outputs:
        samples = session_samples(output, frame_hz, seed, balance_seed)
        for protocol in PROTOCOLS:
            for key in (None, output.language or "unknown"):
                for name in EVENT_TYPES:
                    groups[protocol].setdefault(key, {}).setdefault(name, []).append(samples[protocol][name])
    return GroupedSamples(groups, balance_seed)


def scored_samples(
    model: MMVAP, config: Config, shards_dir: Path, entries: list[IndexEntry], cache: Any = None,
    progress: bool = True,
) -> GroupedSamples:
    """Event samples of the sessions' outputs (:func:`session_outputs`), grouped as scored."""
    outputs = session_outputs(model, config, shards_dir, entries, cache, progress)
    return collect_samples(outputs, config.data.frame_hz, config.train.seed, config.eval.balance_seed)


# --- scores --------------------------------------------------------------------------------


def metric_report(test: GroupedSamples, thresholds: dict[str, dict[str, float]] | None = None) -> dict[str, dict[str, Any]]:
    """One entry per event type: every event (fixed 0.5 and tuned thresholds, per class),
    the same under ``balanced``, and both per language. ``thresholds``: per protocol."""
    report: dict[str, dict[str, Any]] = {}
    for name in EVENT_TYPES:
        entry = _both_protocols(test, None, thresholds, name)
        entry["per_language"] = {lang: _both_protocols(test, lang, thresholds, name) for lang in test.languages}
        report[name] = entry
    return report


def _both_protocols(test: GroupedSamples, language: str | None, thresholds: dict | None, name: str) -> dict[str, Any]:
    def scores(protocol: str) -> dict[str, Any]:
        threshold = None if thresholds is None else thresholds[protocol][name]
        return protocol_scores(test.merged(protocol, language)[name], threshold, CLASS_NAMES[name])

    return {**scores("all"), "balanced": {"seed": test.balance_seed, **scores("balanced")}}


def protocol_scores(samples: EventSamples, tuned: float | None, names: tuple[str, str]) -> dict[str, Any]:
    """Metrics at 0.5 and, given a tuned threshold, at it (each with per-class scores)."""
    fixed = binary_metrics(samples.preds, samples.labels, FIXED_THRESHOLD)
    scores = {**{k: fixed[k] for k in REPORTED}, "threshold": FIXED_THRESHOLD,
              "per_class_accuracy": fixed["per_class_accuracy"], "f1_macro": fixed["f1_macro"],
              "per_class": per_class_metrics(samples.preds, samples.labels, FIXED_THRESHOLD, names)}  # fmt: skip
    if tuned is not None:
        metrics = binary_metrics(samples.preds, samples.labels, tuned)
        scores["tuned"] = {**{k: metrics[k] for k in REPORTED}, "threshold": tuned,
                           "per_class": per_class_metrics(samples.preds, samples.labels, tuned, names)}  # fmt: skip
    return scores


def tune_on(validation: GroupedSamples) -> dict[str, dict[str, float]]:
    """Thresholds per protocol tuned on the validation sessions (all languages; S/H stays 0.5)."""
    return {protocol: tuned_thresholds(validation.merged(protocol)) for protocol in PROTOCOLS}


# --- a run on a split ---------------------------------------------------------------------


@dataclass
class Scoring:
    """What one evaluation scores with: a run's model and config, its cache rule, progress."""

    model: MMVAP
    config: Config
    info: RunInfo
    progress: bool = True
    cache: tuple[Path, CacheInfo] | None = None  # checked by check_cache, for the run's own shards

    def own_shards(self, shards_dir: Path) -> bool:
        """Whether these are the shards the run was trained on (the only ones its feature cache holds)."""
        run_shards = self.info.shards
        return bool(run_shards) and Path(shards_dir).resolve() == Path(run_shards).resolve()

    def check_cache(self, sources: list[tuple[Path, list[IndexEntry]]]) -> None:
        """Check the config's feature cache once for every session scored from the run's own shards."""
        entries = [e for shards_dir, part in sources if self.own_shards(shards_dir) for e in part]
        self.cache = run_cache(self.model, self.config, entries) if entries else None

    def samples(self, shards_dir: Path, entries: list[IndexEntry]) -> GroupedSamples:
        cache = self.cache if self.own_shards(shards_dir) else None
        return scored_samples(self.model, self.config, shards_dir, entries, cache, self.progress)


def evaluate_run(
    run_dir: Path, shards_dir: Path, split: str = "test", fold: int | None = None,
    weights: str = "best", tune: bool = True, progress: bool = True,
    corpora: list[str] | None = None, languages: list[str] | None = None,
) -> dict[str, Any]:
    """Score a trained run on a split: the JSON report (events, both protocols, per language,
    provenance). ``split="all"`` scores every session of ``shards_dir`` (cross-corpus: the
    run's own selection is not applied, thresholds are tuned on the run's own validation
    sessions); ``corpora``/``languages`` select the sessions scored."""
    model, config, info = load_run(run_dir, weights)
    d = config.data
    face_lookahead = check_shards(config, shards_dir)
    fold = d.fold if fold is None else fold
    own_selection = split != "all"
    corpora = (d.corpora if own_selection else []) if corpora is None else corpora
    languages = (d.languages if own_selection else []) if languages is None else languages
    scoring = Scoring(model, config, info, progress)
    test_entries = select_sessions(shards_dir, split, fold, corpora, languages)
    if not test_entries:
        raise SelectionError(f"no {split} sessions in fold {fold} of {shards_dir} for corpora {corpora or 'all'} "
                             f"and languages {languages or 'all'}")  # fmt: skip
    tuned_on = tuning_source(shards_dir, split, fold, corpora, languages, config, info) if tune and split != "val" else None
    scoring.check_cache([(shards_dir, test_entries), *([tuned_on] if tuned_on else [])])
    test = scoring.samples(shards_dir, test_entries)
    thresholds = tune_on(scoring.samples(*tuned_on)) if tuned_on else None
    report: dict[str, Any] = metric_report(test, thresholds)
    report["meta"] = report_meta(scoring, run_dir, shards_dir, split, fold, weights, test_entries, thresholds, tuned_on)
    report["meta"]["selection"] = {"corpora": corpora, "languages": languages, "run_selection": own_selection}
    report["meta"]["face_lookahead_frames"] = face_lookahead
    return report


def tuning_source(
    shards_dir: Path, split: str, fold: int, corpora: list[str], languages: list[str], config: Config, info: RunInfo
) -> tuple[Path, list[IndexEntry]]:
    """(shards, sessions) to tune thresholds on: the validation split of the same shards and
    selection, or for ``split="all"`` the run's own validation sessions."""
    if split == "all":
        shards_dir = Path(info.shards or "")
        if not info.shards or not shards_dir.is_dir():
            raise RunError(f"the run's training shards {shards_dir} are gone: thresholds cannot be tuned; pass --no-tune")
        corpora, languages, fold = config.data.corpora, config.data.languages, config.data.fold
    entries = select_sessions(shards_dir, "val", fold, corpora, languages)
    if not entries:
        raise SelectionError(f"no val sessions in fold {fold} of {shards_dir} to tune thresholds on; pass --no-tune")
    return shards_dir, entries


def setting_of(model: MMVAP, config: Config, training: str) -> str:
    """``causal``, or the non-causal setting with its fixed look-ahead; and how it was trained
    (:func:`~vapmodel.backbone_names.training_setting`) when its training passes were not causal."""
    if model.causal:
        setting = "causal"
    else:
        setting = f"non-causal (the paper's setting; outputs at t see a fixed {config.eval.lookahead_s:g} s of future)"
    return setting if training == CAUSAL_TRAINING else f"{setting}; {training}"


def report_meta(
    scoring: Scoring, run_dir: Path, shards_dir: Path, split: str, fold: int, weights: str,
    entries: list[IndexEntry], thresholds: dict | None, tuned_on: tuple[Path, list[IndexEntry]] | None,
) -> dict[str, Any]:
    """Provenance of an evaluation report: run, shards, sessions, protocols, inference, versions."""
    model, config = scoring.model, scoring.config
    d = config.data
    plan = WindowPlan.for_model(model, config)
    training = training_setting(config.backbone.options.get("batchnorm"))
    return {
        "run": str(Path(run_dir).resolve()), "weights": f"{weights}.safetensors", "shards": str(Path(shards_dir).resolve()),
        "split": split, "fold": fold, "sessions": [e.id for e in entries],
        "causal": model.causal, "setting": setting_of(model, config, training), "training": training,
        "lookahead_s": 0.0 if plan.lookahead is None else plan.lookahead / d.frame_hz,
        "modality": config.model.modality, "backbone": config.backbone.name,
        # thresholds of every event (the format `vapmodel predict` reads), and of the balanced protocol
        **{key: (thresholds or {}).get(protocol) or dict.fromkeys(EVENT_TYPES, FIXED_THRESHOLD)
           for key, protocol in (("thresholds", "all"), ("thresholds_balanced", "balanced"))},
        "tuned_on": None if tuned_on is None else {"shards": str(Path(tuned_on[0]).resolve()), "split": "val",
                                                    "sessions": [e.id for e in tuned_on[1]]},
        "protocols": {"all": "every event frame; BC-prediction negatives: one seeded 0.5 s window per negative region",
                      "balanced": {"seed": config.eval.balance_seed,
                                   "rule": "per session: holds subsampled to the shifts, hold-predictions to the "
                                           "shift-predictions, BC-prediction negatives to the BC-prediction positives"}},
        "inference": "each chunk once (vapmodel.inference)" if plan.lookahead is None
                     else "one window per frame, ending lookahead_s after it",
        "context_s": d.context_s, "step_s": plan.step / d.frame_hz,
        "versions": tool_versions(), "trained": scoring.info.versions,
    }  # fmt: skip
