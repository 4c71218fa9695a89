"""Interop: predictions as NOVA / ELAN / Praat files, runs as model folders with a model card."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import (
    OVERRIDES,
    FrameConvBackbone,
    runs,
    write_split_shards,
    write_test_shards,
    write_tiny_run,
)

from vapdata.annotations.nova import SchemeType, read_annotation
from vapdata.build.config import BuildConfig
from vapdata.events import EVENT_TYPES
from vapdata.index import read_index, write_index
from vapmodel.cli import main
from vapmodel.config import load_config
from vapmodel.model_folder import write_model_card, write_model_folder
from vapmodel.predict import PredictionTable, read_table
from vapmodel.predicted_events import RULES, moments_report
from vapmodel.prediction_annotations import MOMENT_SCHEMES, write_prediction_annotations
from vapmodel.runs import RunError
from vapmodel.stream import StreamingPredictor

TINY = ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"]
TRACKER = {"detector": "haar", "crop": "talknet", "face_lookahead": 0}
THRESHOLDS = dict.fromkeys(EVENT_TYPES, 0.5)
ROLES = ("expert", "novice")
N_FRAMES = 120  # frames of the built test session


# --- predictions as annotation files ---------------------------------------------------


@pytest.fixture(scope="module")
def table() -> PredictionTable:
    """20 s of alternating turns with silences between them, and noisy probabilities."""
    rng = np.random.default_rng(0)
    n = 500
    va = np.full((n, 2), 0.05, np.float32)
    for start in range(0, n, 100):
        va[start : start + 40, 0] = 0.95
        va[start + 50 : start + 85, 1] = 0.95
    p_now, p_future = (rng.uniform(0, 1, (n, 2)).astype(np.float32) for _ in range(2))
    return PredictionTable(25, p_now, p_future, va, np.ones((n, 2), bool))


def listed_moments(report: dict) -> set[tuple]:
    return {(m["type"], m["speaker"], round(m["start_s"], 3), round(m["end_s"], 3)) for m in report["events"]}


def nova_moments(folder: Path, roles: tuple[str, str]) -> set[tuple]:
    """Moments of the discrete NOVA files, read back by vapdata's reader."""
    found = set()
    for key, role in zip("ab", roles):
        for scheme in MOMENT_SCHEMES:
            annotation = read_annotation(folder / f"{scheme}.{role}.mmvap.annotation")
            assert annotation.type is SchemeType.DISCRETE and annotation.role == role and not annotation.warnings
            found |= {(annotation.label_name(row.label), key, round(row.start, 3), round(row.end, 3))
                      for row in annotation.rows}  # fmt: skip
    return found


def tier_moments(tiers: dict[str, list[tuple[float, float, str]]], roles: tuple[str, str]) -> set[tuple]:
    """Moments of '<role> <type>' tiers given as {name: [(start_s, end_s, label)]}."""
    found = set()
    for key, role in zip("ab", roles):
        for kind in RULES:
            for start, end, label in tiers[f"{role} {kind}"]:
                assert label == kind
                found.add((kind, key, round(start, 3), round(end, 3)))
    return found


def eaf_tiers(path: Path) -> dict[str, list[tuple[float, float, str]]]:
    from pympi.Elan import Eaf

    eaf = Eaf(str(path))
    return {name: [(s / 1000, e / 1000, v) for s, e, v, *_ in eaf.get_annotation_data_for_tier(name)]
            for name in eaf.get_tier_names()}  # fmt: skip


def textgrid_tiers(path: Path) -> dict[str, list[tuple[float, float, str]]]:
    from praatio import textgrid

    grid = textgrid.openTextgrid(str(path), includeEmptyIntervals=False)
    return {name: [(e.start, e.end, e.label) for e in grid.getTier(name).entries] for name in grid.tierNames}


def test_annotation_files_hold_exactly_the_listed_moments(table: PredictionTable, tmp_path: Path) -> None:
    report = moments_report(table, THRESHOLDS, "test")
    assert all(report["counts"][kind] > 0 for kind in RULES), report["counts"]  # every moment type is there
    media = [tmp_path / "rec" / "A.wav", tmp_path / "rec" / "B.mp4"]
    paths = write_prediction_annotations(tmp_path, table, report, "noxi/001", ROLES, media)
    assert {p.name for p in paths} >= {"noxi-001.eaf", "noxi-001.TextGrid", "shift_hold.expert.mmvap.annotation"}
    from pympi.Elan import Eaf

    linked = Eaf(str(tmp_path / "noxi-001.eaf")).get_linked_files()  # ELAN opens the recording with them
    assert [(f["MEDIA_URL"], f["RELATIVE_MEDIA_URL"], f["MIME_TYPE"]) for f in linked] == [
        (media[0].resolve().as_uri(), "./rec/A.wav", "audio/x-wav"), (media[1].resolve().as_uri(), "./rec/B.mp4", "video/mp4")]
    expected = listed_moments(report)
    assert nova_moments(tmp_path, ROLES) == expected
    eaf, grid = eaf_tiers(tmp_path / "noxi-001.eaf"), textgrid_tiers(tmp_path / "noxi-001.TextGrid")
    assert set(eaf) == set(grid) == {f"{r} {k}" for r in ROLES for k in [*RULES, "VA"]}
    assert tier_moments(eaf, ROLES) == tier_moments(grid, ROLES) == expected
    for speaker, role in enumerate(ROLES):  # VA tiers: the stretches the model's VA is on (0.95 vs 0.05)
        spans = [(s / 25, e / 25) for s, e in runs(table.va[:, speaker] > 0.5)]
        for tiers in (eaf, grid):
            assert [(round(s, 3), round(e, 3)) for s, e, _ in tiers[f"{role} VA"]] == spans


def test_nova_continuous_schemes_and_confidences(table: PredictionTable, tmp_path: Path) -> None:
    report = moments_report(table, THRESHOLDS, "test")
    write_prediction_annotations(tmp_path, table, report, "noxi/001", ROLES)
    for speaker, role in enumerate(ROLES):
        for name in ("p_now", "p_future", "va"):
            annotation = read_annotation(tmp_path / f"{name}.{role}.mmvap.annotation")
            scores, _ = annotation.scores()
            assert annotation.sr == 25 and (annotation.min_score, annotation.max_score) == (0, 1)
            np.testing.assert_array_equal(scores, getattr(table, name)[:, speaker])  # float32 exact
    holds = read_annotation(tmp_path / "shift_hold.expert.mmvap.annotation")
    scores = {(m["type"], round(m["start_s"], 3)): m["score"] for m in report["events"] if m["speaker"] == "a"}
    assert {holds.label_name(row.label) for row in holds.rows} == {"shift", "hold"}
    for row in holds.rows:  # a hold's confidence is 1 - the listener's p_now, a shift's the p_now itself
        name = holds.label_name(row.label)
        score = scores[(name, round(row.start, 3))]
        assert row.conf == pytest.approx(1 - score if name == "hold" else score, abs=1e-6)


def test_nova_files_read_with_the_nova_projects_own_reader(table: PredictionTable, tmp_path: Path) -> None:
    handler_module = pytest.importorskip("nova_utils.data.handler.file_handler")
    report = moments_report(table, THRESHOLDS, "test")
    write_prediction_annotations(tmp_path, table, report, "noxi/001", ROLES)
    handler = handler_module.FileHandler()
    found = set()
    for key, role in zip("ab", ROLES):
        continuous = handler.load(tmp_path / f"p_now.{role}.mmvap.annotation")
        assert continuous.annotation_scheme.sample_rate == 25
        np.testing.assert_array_equal(continuous.data["score"], table.p_now[:, "ab".index(key)])
        for scheme, labels in MOMENT_SCHEMES.items():
            annotation = handler.load(tmp_path / f"{scheme}.{role}.mmvap.annotation")
            assert annotation.meta_data.role == role
            found |= {(labels[int(row["id"])], key, frame_time(row["from"]), frame_time(row["to"]))
                      for row in np.atleast_1d(annotation.data)}  # fmt: skip
    assert found == listed_moments(report)


def frame_time(ms: int) -> float:
    """nova_utils' integer milliseconds (truncated from seconds) back on the 40 ms frame grid."""
    return round(round(int(ms) / 40) * 0.04, 3)


def test_roles_fall_back_to_speaker_keys(table: PredictionTable, tmp_path: Path) -> None:
    report = moments_report(table, THRESHOLDS, "test")
    write_prediction_annotations(tmp_path, table, report, "rec", ("user", "user"))  # not two distinct roles
    assert (tmp_path / "p_now.a.mmvap.annotation").is_file() and (tmp_path / "va.b.mmvap.annotation").is_file()


# --- the command, on a built NoXi session, and model folders -------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = write_tiny_run(tmp_path_factory.mktemp("run"), TINY, build_config=TRACKER)
    info = json.loads((run / "run.json").read_text())
    info["sessions"] = {"train": ["noxi/003", "noxi/004"], "val": ["noxi/005"]}  # as training records them
    (run / "run.json").write_text(json.dumps(info))
    write_eval_report(run / "eval_test.json")
    return run


def write_eval_report(path: Path, threshold: float = 0.37) -> None:
    """An evaluation report as `vapmodel evaluate` writes it (the parts the card and predict read)."""
    scores = {"accuracy": 0.8, "f1": 0.61, "balanced_accuracy": 0.7, "support": 40, "threshold": 0.5}
    report = {name: {**scores, "tuned": {**scores, "balanced_accuracy": 0.75, "threshold": threshold}}
              for name in EVENT_TYPES}  # fmt: skip
    report["meta"] = {"split": "test", "fold": 0, "sessions": ["noxi/001", "noxi/002"],
                      "thresholds": dict.fromkeys(EVENT_TYPES, threshold), "tuned_on": {"split": "val"}}  # fmt: skip
    path.write_text(json.dumps(report))


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("shards")
    write_test_shards(folder, {"noxi/001": (N_FRAMES, "fr")})
    write_index(folder, [dataclasses.replace(e, roles=list(ROLES)) for e in read_index(folder)])
    return folder


def predict(checkpoint: Path, shards: Path, out: Path) -> dict:
    code = main(["predict", "--checkpoint", str(checkpoint), "--shards", str(shards), "--session", "noxi/001",
                 "--out", str(out / "p.parquet"), "--events", str(out / "events.json"),
                 "--annotations", str(out / "annotations"), "--no-progress"])  # fmt: skip
    assert code == 0
    return json.loads((out / "events.json").read_text())


def test_predict_writes_annotations_with_the_sessions_roles(run_dir: Path, shards: Path, tmp_path: Path) -> None:
    report = predict(run_dir, shards, tmp_path)
    folder = tmp_path / "annotations"
    assert nova_moments(folder, ROLES) == listed_moments(report)
    assert tier_moments(eaf_tiers(folder / "noxi-001.eaf"), ROLES) == listed_moments(report)
    assert tier_moments(textgrid_tiers(folder / "noxi-001.TextGrid"), ROLES) == listed_moments(report)
    assert len(read_annotation(folder / "va.novice.mmvap.annotation").rows) == N_FRAMES


def test_a_model_folder_runs_on_its_own(run_dir: Path, shards: Path, tmp_path: Path) -> None:
    folder = tmp_path / "export" / "model"
    assert main(["export", "--checkpoint", str(run_dir), "--format", "hf", "--out", str(folder)]) == 0
    moved = tmp_path / "elsewhere"
    shutil.copytree(folder, moved)
    shutil.rmtree(tmp_path / "export")  # nothing of the run or the export is left to lean on
    assert {p.name for p in moved.iterdir()} == {"model.safetensors", "config.yaml", "build_config.json",
                                                   "model.json", "eval_test.json", "README.md"}  # fmt: skip
    assert (moved / "model.safetensors").read_bytes() == (run_dir / "best.safetensors").read_bytes()
    assert json.loads((moved / "model.json").read_text())["live"]["detector"] == "haar"

    audio = np.random.default_rng(0).uniform(-0.3, 0.3, (2, 640 * 10)).astype(np.float32)
    from_run, from_folder = StreamingPredictor.from_run(run_dir), StreamingPredictor.from_run(moved)
    assert from_folder.build_config == BuildConfig(**TRACKER)  # the face tracker's settings travel with the folder
    a, b = from_run.steps(audio), from_folder.steps(audio)
    np.testing.assert_array_equal(a.p_now, b.p_now)

    report = predict(moved, shards, tmp_path / "pred")
    assert report["thresholds"] == dict.fromkeys(EVENT_TYPES, 0.37) and str(moved) in report["thresholds_from"]
    assert len(read_table(tmp_path / "pred" / "p.parquet")) == N_FRAMES

    from vapmodel.serve import predictor_factory

    factory, info = predictor_factory(moved)
    assert factory().frame_hz == 25 and info["model"]["causal"] is True


def test_the_model_card_holds_licence_metrics_use_and_limits(run_dir: Path, tmp_path: Path) -> None:
    from huggingface_hub import ModelCard

    card = ModelCard.load(write_model_folder(run_dir, tmp_path / "model") / "README.md")
    data = card.data.to_dict()
    assert data["license"] == "mit" and data["library_name"] == "mmvap" and data["backbone"] == "talknet"
    assert data["datasets"] == ["noxi"] and "turn-taking" in data["tags"]
    results = card.data.eval_results
    assert len(results) == len(EVENT_TYPES) * 2 and {r.metric_type for r in results} == {"balanced_accuracy", "f1"}
    assert {r.metric_value for r in results if r.metric_type == "balanced_accuracy"} == {0.75}  # tuned threshold
    for heading in ("## Intended use", "## Limits", "## How to run", "## Evaluation", "## Licence"):
        assert heading in card.text
    assert "StreamingPredictor.from_run" in card.text and "detector `haar`" in card.text
    assert "batch-statistics" not in card.text  # trained causally: nothing to say

    whisper = tmp_path / "wf_run"
    shutil.copytree(run_dir, whisper)
    config = yaml.safe_load((whisper / "config.yaml").read_text())
    config["backbone"]["name"] = "whisper_flamingo"
    (whisper / "config.yaml").write_text(yaml.safe_dump(config))
    card = ModelCard.load(write_model_card(whisper))
    assert card.data.license == "other" and card.data.license_name == "av-hubert-license"
    assert "non-commercial" in card.data.tags and "Non-commercial research use only" in card.text


def test_model_folder_refusals(run_dir: Path, tmp_path: Path) -> None:
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="not a model folder"):
        write_model_folder(run_dir, tmp_path / "busy")
    folder = write_model_folder(run_dir, tmp_path / "model")
    write_model_folder(run_dir, folder)  # an earlier export is replaced
    with pytest.raises(RunError, match="already a model folder"):
        write_model_folder(folder, tmp_path / "again")
    with pytest.raises(RunError, match="missing"):
        write_model_folder(tmp_path / "busy", tmp_path / "other")
    (folder / "model.json").write_text("{")
    with pytest.raises(RunError, match="model.json"):
        StreamingPredictor.from_run(folder)


def test_a_finished_training_run_has_its_card(tmp_path: Path) -> None:
    from huggingface_hub import ModelCard

    from vapmodel.train import train

    shards = write_split_shards(tmp_path / "shards", {"synth/s0": (250, "en"), "synth/s1": (250, "fr"),
                                                      "synth/s2": (250, "en")}, n_folds=2)  # fmt: skip
    run = train(load_config("tiny", [*OVERRIDES, "train.epochs=1"]), shards, tmp_path / "run",
                FrameConvBackbone(), progress=False)  # fmt: skip
    card = ModelCard.load(run / "README.md")
    assert card.data.license == "mit" and "synth" in card.data.datasets
    assert "Not evaluated yet" in card.text and set(card.data.language) <= {"en", "fr"}
