"""Evaluation: every frame predicted once, stitching equals one pass, a fixed look-ahead for
non-causal models, both protocols and per-class metrics by hand, reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SMALL_LAYOUT, FrameConvBackbone, chunk_of, session_arrays, write_test_shards

from vapdata.events import EVENT_TYPES
from vapdata.splits import SplitSession, make_splits, write_splits
from vapmodel.cli import main
from vapmodel.config import ModelConfig
from vapmodel.cv import summarise
from vapmodel.evaluate import (
    SessionOutput,
    WindowPlan,
    collect_samples,
    metric_report,
    predict_session,
    prediction_windows,
)
from vapmodel.model import MMVAP
from vapmodel.objective import p_now_p_future
from vapmodel.reports import markdown_table, summary_table, write_json


@pytest.mark.parametrize(("first", "end", "context", "step"), [(0, 97, 20, 7), (30, 61, 20, 5), (0, 10, 20, 3)])
def test_prediction_windows_predict_every_frame_once_from_its_past(first, end, context, step) -> None:
    windows = prediction_windows(first, end, WindowPlan(context, step))
    predicted = [t for _, _, p, q in windows for t in range(p, q)]
    assert predicted == list(range(first, end))
    for start, stop, p, q in windows:
        assert stop == q and stop - start <= context and start == max(0, stop - context)
        assert p == 0 or stop - p <= step


@pytest.mark.parametrize(("first", "end", "limit"), [(0, 60, 80), (30, 61, 61), (0, 10, 12)])
def test_a_fixed_lookahead_gives_every_frame_the_same_future(first, end, limit) -> None:
    plan = WindowPlan(context=20, step=1, lookahead=5)
    windows = prediction_windows(first, end, plan, limit)
    assert [p for _, _, p, _ in windows] == list(range(first, end))
    for start, stop, p, q in windows:
        assert q == p + 1 and stop == min(p + 1 + 5, limit) and start == max(0, stop - 20)


def test_non_causal_frames_see_exactly_the_lookahead_across_chunks() -> None:
    """Frame t of a non-causal model equals one forward over [t + 1 + L − context, t + 1 + L)."""
    torch.manual_seed(0)
    config = ModelConfig(dim=16, layers=1, heads=2, dropout=0.0, context_limit_s=0.4, causal=False, finetune="full")
    model = MMVAP(FrameConvBackbone(causal=False), config).eval()
    n_frames, context, lookahead = 25 * 13, 40, 6
    arrays = session_arrays(n_frames, 1)
    arrays["audio"] = np.random.default_rng(1).uniform(-1, 1, arrays["audio"].shape).astype(np.float32)
    chunks = [chunk_of(arrays, span) for span in SMALL_LAYOUT.chunks(n_frames)]
    output = predict_session(model, chunks, WindowPlan(context, 1, lookahead), batch_size=16)
    audio, faces = torch.from_numpy(arrays["audio"]), torch.from_numpy(arrays["faces"])
    chunk_edge = chunks[1].start_frame + context - lookahead  # chunk 1 takes over here
    for t in (0, 3, 150, chunk_edge - 1, chunk_edge, n_frames - 20):
        stop = t + 1 + lookahead
        start = max(0, stop - context)
        with torch.no_grad():
            out = model.predict(audio[None, :, start * 640 : stop * 640], faces[None, :, start:stop])
        now, _ = p_now_p_future(out.vap_logits.softmax(-1)[0])
        np.testing.assert_allclose(output.p_now[t], now[t - start].numpy(), atol=1e-5)


def test_sliding_inference_over_chunks_equals_one_causal_pass() -> None:
    torch.manual_seed(0)
    config = ModelConfig(dim=16, layers=1, heads=2, dropout=0.0, context_limit_s=0.2, finetune="full")
    model = MMVAP(FrameConvBackbone(), config).eval()  # reaches 2 attentions · 4 + 2 = 10 frames back
    n_frames = 25 * 19
    arrays = session_arrays(n_frames, 0)
    rng = np.random.default_rng(0)
    arrays["audio"] = rng.uniform(-1, 1, arrays["audio"].shape).astype(np.float32)
    chunks = [chunk_of(arrays, span) for span in SMALL_LAYOUT.chunks(n_frames)]
    assert len(chunks) > 2
    output = predict_session(model, reversed(chunks), WindowPlan(context=50, step=12), batch_size=3)
    np.testing.assert_array_equal(output.va, arrays["va"])
    with torch.no_grad():
        full = model.predict(torch.from_numpy(arrays["audio"])[None], torch.from_numpy(arrays["faces"])[None])
    now, future = p_now_p_future(full.vap_logits.softmax(-1)[0])
    np.testing.assert_allclose(output.p_now, now.numpy(), atol=1e-5)
    np.testing.assert_allclose(output.p_future, future.numpy(), atol=1e-5)


def shift_hold_session() -> SessionOutput:
    """40 s: A 0–8 s, B 8.5–16 s, A 16.5–24 s, A again 24.5–32 s, B 32.5–40 s.

    Three shifts (8 s -> B, 16 s -> A, 32 s -> B) and one hold (24 s, A), each a
    0.5 s = 12-frame silence. p_now says "A" (0.8) everywhere.
    """
    va = np.zeros((1000, 2), np.uint8)
    for speaker, (start, end) in [(0, (0, 8)), (1, (8.5, 16)), (0, (16.5, 24)), (0, (24.5, 32)), (1, (32.5, 40))]:
        va[int(start * 25) : int(end * 25), speaker] = 1
    p_now = np.tile([0.8, 0.2], (1000, 1))
    return SessionOutput("synth/x", "en", va, p_now, p_now.copy())


def test_shift_hold_metrics_match_a_hand_computation() -> None:
    report = metric_report(collect_samples([shift_hold_session()], 25))
    scores = report["shift_hold"]
    # shift frames: 12 -> A predicted right (0.8), 24 -> B wrong (0.2); hold frames: 12 right (1 - 0.8)
    assert scores["support"] == [12, 36]
    assert scores["accuracy"] == pytest.approx(24 / 48)
    assert scores["balanced_accuracy"] == pytest.approx((1 + 1 / 3) / 2)
    # class 1: P 1, R 1/3 -> F1 0.5; class 0: P 1/3, R 1 -> F1 0.5; weighted by support: 0.5
    assert scores["f1"] == pytest.approx(0.5)
    assert scores["per_language"]["en"]["accuracy"] == pytest.approx(0.5)
    shift, hold = scores["per_class"]["shift"], scores["per_class"]["hold"]
    assert (shift["precision"], shift["recall"], shift["support"]) == (pytest.approx(1.0), pytest.approx(1 / 3), 36)
    assert (hold["precision"], hold["recall"], hold["support"]) == (pytest.approx(1 / 3), pytest.approx(1.0), 12)
    assert shift["f1"] == pytest.approx(0.5) and hold["f1"] == pytest.approx(0.5)


def hold_heavy_session() -> SessionOutput:
    """40 s: A speaks 0–8, 8.5–16 and 16.5–24 s (two holds), B 24.5–40 s (one shift)."""
    va = np.zeros((1000, 2), np.uint8)
    for speaker, (start, end) in [(0, (0, 8)), (0, (8.5, 16)), (0, (16.5, 24)), (1, (24.5, 40))]:
        va[int(start * 25) : int(end * 25), speaker] = 1
    p_now = np.tile([0.8, 0.2], (1000, 1))
    return SessionOutput("synth/h", "en", va, p_now, p_now.copy())


def test_balanced_protocol_subsamples_holds_to_the_shifts_seeded_and_recorded() -> None:
    report = metric_report(collect_samples([hold_heavy_session()], 25, balance_seed=7))
    shift_hold = report["shift_hold"]
    assert shift_hold["support"] == [24, 12]  # every event: two holds, one shift (12 frames each)
    assert shift_hold["balanced"]["support"] == [12, 12] and shift_hold["balanced"]["seed"] == 7
    assert shift_hold["balanced"]["per_class"]["hold"]["support"] == 12
    again = metric_report(collect_samples([hold_heavy_session()], 25, balance_seed=7))
    assert json.dumps(again["shift_hold"]["balanced"]) == json.dumps(shift_hold["balanced"])  # NaN-safe


def test_report_has_every_event_type_and_language(tmp_path: Path) -> None:
    other = shift_hold_session()
    other.language, other.session = "fr", "synth/y"
    other.p_now = 1 - other.p_now
    test = collect_samples([shift_hold_session(), other], 25)
    thresholds = {protocol: dict.fromkeys(EVENT_TYPES, 0.3) for protocol in ("all", "balanced")}
    report = metric_report(test, thresholds)
    for name in EVENT_TYPES:
        assert {"accuracy", "f1", "balanced_accuracy", "support", "per_language", "tuned", "per_class", "balanced"} <= set(report[name])
        assert {"accuracy", "f1", "balanced_accuracy", "support", "per_class", "tuned", "seed"} <= set(report[name]["balanced"])
        assert set(report[name]["tuned"]["per_class"]) == set(report[name]["per_class"])
        assert set(report[name]["per_language"]) == {"en", "fr"}
        assert "balanced" in report[name]["per_language"]["fr"]
    assert report["shift_hold"]["support"] == [24, 72]
    assert report["shift_hold"]["per_language"]["fr"]["accuracy"] == pytest.approx(24 / 48)
    path = tmp_path / "report.json"
    write_json(path, report)
    assert json.loads(path.read_text())["shift_hold"]["tuned"]["threshold"] == 0.3
    table = markdown_table(report)
    assert table.count("| shift_hold |") == 3


@pytest.mark.slow
def test_train_and_evaluate_commands_end_to_end(tmp_path: Path) -> None:
    """`vapmodel train` then `vapmodel evaluate` with the real tiny TalkNet on generated shards."""


    shards = tmp_path / "shards"
    entries = write_test_shards(shards, {"synth/a": (225, "en"), "synth/b": (225, "fr"), "synth/c": (250, "en")})
    run = tmp_path / "run"
    train_args = ["train", "--shards", str(shards), "--config", "tiny", "--out", str(run), "--no-progress",
                  "--set", "data.context_s=2", "--set", "train.epochs=1", "--set", "train.max_steps_per_epoch=2",
                  "--set", "train.val_events=false", "--set", "data.batch_size=2", "--set", "eval.step_s=1.0",
                  "--set", "backbone.options.batchnorm=batch"]  # trained as the demo model is: recorded
    assert main(train_args) == 2  # no splits.json yet: a one-line error, not a traceback
    sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(shards / "splits.json", make_splits(sessions, n_folds=1, seed=0))
    assert main(train_args) == 0
    assert main(train_args) == 2  # refuses to overwrite a run
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(run), "--shards", str(shards), "--out", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert set(EVENT_TYPES) <= set(report) and report["meta"]["causal"] is True
    assert report["meta"]["training"].startswith("trained with batch-statistics BatchNorm")
    assert report["meta"]["setting"] == f"causal; {report['meta']['training']}"
    assert "batch-statistics BatchNorm" in (run / "README.md").read_text()  # and the model card says so
    assert report["meta"]["split"] == "test" and out.with_suffix(".md").is_file()
    png = tmp_path / "plot.png"
    plot = ["plot", "--checkpoint", str(run), "--shards", str(shards), "--session", "synth/a", "--out", str(png)]
    assert main(plot) == 0 and png.read_bytes()[:4] == b"\x89PNG"
    assert main([*plot[:6], "synth/nope", *plot[7:]]) == 2


def fake_report(f1: float, lang_f1: dict[str, float]) -> dict:
    def scores(value: float) -> dict:
        return {"accuracy": value, "f1": value, "balanced_accuracy": value, "support": [1, 1],
                "tuned": {"f1": value + 0.1}, "balanced": {"f1": value - 0.1}}

    entry = {**scores(f1), "per_language": {lang: scores(v) for lang, v in lang_f1.items()}}
    return {name: entry for name in EVENT_TYPES}


def test_cv_summary_is_mean_and_sample_std_over_folds() -> None:
    summary = summarise([fake_report(0.6, {"en": 0.5}), fake_report(0.8, {"en": 0.7, "fr": 0.9})])
    entry = summary["shift_prediction"]["all"]
    assert entry["f1"]["mean"] == pytest.approx(0.7) and entry["f1"]["n"] == 2
    assert entry["f1"]["std"] == pytest.approx(np.std([0.6, 0.8], ddof=1))
    assert entry["tuned_f1"]["mean"] == pytest.approx(0.8)
    assert entry["balanced_f1"]["mean"] == pytest.approx(0.6)
    assert summary["shift_prediction"]["fr"]["f1"] == {"mean": pytest.approx(0.9), "std": 0.0, "n": 1}
    assert "0.700 ± 0.141" in summary_table(summary, "cv")


@pytest.mark.slow
def test_cv_command_runs_every_fold_and_resumes(tmp_path: Path) -> None:


    shards = tmp_path / "shards"
    entries = write_test_shards(shards, {f"synth/{k}": (225, "en" if k % 2 else "fr") for k in range(3)})
    sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(shards / "splits.json", make_splits(sessions, n_folds=2, seed=0))
    out = tmp_path / "cv"
    args = ["cv", "--shards", str(shards), "--folds", "2", "--config", "tiny", "--out", str(out), "--no-progress",
            "--set", "data.context_s=2", "--set", "train.epochs=1", "--set", "train.max_steps_per_epoch=1",
            "--set", "train.val_events=false", "--set", "data.batch_size=2", "--set", "eval.step_s=1.0"]
    assert main([*args[:4], "3", *args[5:]]) == 2  # more folds than splits.json has
    assert main(args) == 0
    result = json.loads((out / "cv.json").read_text())
    assert len(result["folds"]) == 2 and result["meta"]["causal"] is True
    assert {r["meta"]["fold"] for r in result["folds"]} == {0, 1}
    stamp = (out / "fold_0" / "eval_test.json").stat().st_mtime_ns
    assert main(args) == 0  # finished folds are reused, not retrained
    assert (out / "fold_0" / "eval_test.json").stat().st_mtime_ns == stamp
    assert "± " in (out / "cv.md").read_text()
