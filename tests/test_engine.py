"""Exported engines (`vapmodel export --format onnx`): fp32 equals torch, int8 stays close on
real faces and a trained run, engine.json records what it should, other weights are refused."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest
import soxr
import torch
from helpers import batchnorms, randomise_batchnorm_statistics, write_session_shards

from vapdata.constants import SAMPLE_RATE, SAMPLES_PER_FRAME
from vapdata.events import EVENT_TYPES
from vapdata.faces import iter_face_crops
from vapdata.media.video import TimelineStream
from vapdata.shards import file_sha256
from vapmodel.cli import main
from vapmodel.config import load_config
from vapmodel.engine import (
    ENGINE_FILE,
    EngineError,
    EngineInfo,
    OnnxFrontend,
    load_engine,
    model_sha256,
)
from vapmodel.metrics import FIXED_THRESHOLD
from vapmodel.model import MMVAP, build_model, compute_losses
from vapmodel.predict import PredictionTable
from vapmodel.predicted_events import predicted_moments
from vapmodel.runs import RunInfo, load_run, save_weights, write_run_files
from vapmodel.serve import predictor_factory
from vapmodel.stream import StreamingPredictor

TINY = ["model.context_limit_s=2.0"]
SESSION_FRAMES = 1500  # one minute
STEPPED_FRAMES = 30  # fed one at a time; the rest in chunks
CHUNKS = (1, 7, 25, 50)
CLIP_FRAMES = 75  # a GRID clip: 3 s


def save_run(run_dir: Path, model: MMVAP, config) -> Path:
    write_run_files(run_dir, config, RunInfo(shards=None, causal=model.causal))
    save_weights(model, run_dir / "best.safetensors")
    return run_dir


def random_run(run_dir: Path, seed: int) -> Path:
    """A tiny run whose BatchNorm statistics are far from their initial values (folding them matters)."""
    torch.manual_seed(seed)
    config = load_config("tiny", TINY)
    model = build_model(config).eval()
    randomise_batchnorm_statistics(model, torch.Generator().manual_seed(seed + 3), 0.5)
    return save_run(run_dir, model, config)


def export(run_dir: Path, out: Path, *options: str) -> int:
    return main(["export", "--checkpoint", str(run_dir), "--format", "onnx", "--out", str(out), "--no-progress", *options])


def random_session(frames: int, seed: int = 1) -> dict[str, np.ndarray]:
    """Audio (2, 640·T), faces (2, T, 112, 112) and a face mask (2, T) with gaps."""
    rng = np.random.default_rng(seed)
    audio = rng.uniform(-0.5, 0.5, (2, frames * SAMPLES_PER_FRAME)).astype(np.float32)
    faces = rng.integers(0, 256, (2, frames, 112, 112), dtype=np.uint8)
    mask = np.ones((2, frames), bool)
    mask[0, frames // 3 : frames // 3 + 40] = False
    mask[1, frames // 2 :: 7] = False
    return {"audio": audio, "faces": faces, "mask": mask}


def streamed(predictor: StreamingPredictor, session: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The first STEPPED_FRAMES frames through step(), the rest through steps() in chunks of CHUNKS frames."""
    audio, faces, mask = session["audio"], session["faces"], session["mask"]
    rows: dict[str, list[np.ndarray]] = {"p_now": [], "p_future": [], "va": []}
    n_frames, t, index = faces.shape[1], 0, 0
    predictor.reset()
    while t < n_frames:
        n = 1 if t < STEPPED_FRAMES else min(CHUNKS[index % len(CHUNKS)], n_frames - t)
        piece = audio[:, t * SAMPLES_PER_FRAME : (t + n) * SAMPLES_PER_FRAME]
        if n == 1 and t < STEPPED_FRAMES:
            out = predictor.step(piece, faces[:, t], mask[:, t])
            values = {key: getattr(out, key)[None] for key in rows}
        else:
            out = predictor.steps(piece, faces[:, t : t + n], mask[:, t : t + n])
            values = {key: getattr(out, key) for key in rows}
            index += 1
        for key in rows:
            rows[key].append(values[key])
        t += n
    return {key: np.concatenate(value) for key, value in rows.items()}


# --- fp32 --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_run(tmp_path_factory.mktemp("run"), seed=0)


@pytest.fixture(scope="module")
def fp32_engine(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("engines") / "fp32"
    assert export(run_dir, out, "--check-frames", "100", "--calibration-frames", "40") == 0
    return out


def test_fp32_engine_equals_torch_over_1500_streamed_frames(run_dir: Path, fp32_engine: Path) -> None:
    session = random_session(SESSION_FRAMES)
    engine = StreamingPredictor.from_run(run_dir, engine=fp32_engine)
    assert engine.frontend is not None and engine.new_stream().frontend is engine.frontend
    reference = StreamingPredictor.from_run(run_dir)
    expected, got = streamed(reference, session), streamed(engine, session)
    for key in expected:
        assert got[key].shape == (SESSION_FRAMES, 2)
        np.testing.assert_allclose(got[key], expected[key], atol=1e-4, rtol=0)
    # the engine's frontend state (the stem's input tail) is one fixed-size entry per stream
    (tail,) = [value for key, value in engine.state.items() if key == engine.frontend.state_key]
    assert tuple(tail.shape) == (2, 1, 4, 112, 112)
    # the audio encoder ran in its graph: its state entries (conv tails, squeeze-excitation windows
    # grown to their cap) are those the torch stream holds, as bounded
    assert engine.frontend.trunk_inputs == ("mfcc",) and engine.frontend.audio_state
    windows = [key for key, shape in engine.frontend.audio_state.items() if shape[-1] == 0]
    assert windows and len(windows) < len(engine.frontend.audio_state)
    for key in engine.frontend.audio_state:
        assert engine.state[key].shape == reference.state[key].shape
        np.testing.assert_allclose(engine.state[key], reference.state[key], atol=1e-4, rtol=0)
    context = reference.context_frames
    assert {reference.state[key].shape[-1] for key in windows} <= {context * rate - 1 for rate in (1, 2, 4)}


def test_engine_json_records_precision_hashes_calibration_and_accuracy(run_dir: Path, fp32_engine: Path) -> None:
    raw = json.loads((fp32_engine / ENGINE_FILE).read_text())
    info = load_engine(fp32_engine)
    assert EngineInfo.from_dict(raw, "engine.json") == info and info.to_dict() == raw
    assert (raw["format_version"], raw["engine_format"], raw["precision"], raw["opset"]) == (1, "onnx", "fp32", 17)
    model, _, _ = load_run(run_dir)
    assert info.weights_sha256 == file_sha256(run_dir / "best.safetensors")
    assert info.model_sha256 == model_sha256(model)
    assert info.frontend_sha256 == model_sha256(model, info.frontend) != info.model_sha256
    assert info.backbone == "TalkNet" and info.weights == "best"
    assert [(p.name, p.precision, p.int8_cosine) for p in info.parts] == [
        ("visual_stem", "fp32", None), ("visual_resnet", "fp32", None), ("audio_encoder", "fp32", None)]
    assert sorted(path.name for path in fp32_engine.iterdir()) == sorted([ENGINE_FILE, *(p.file for p in info.parts)])
    assert info.calibration.shards is None and info.calibration.sessions == ["random"]
    assert info.calibration.held_out_frames == info.accuracy.frames == 100
    assert 0 < info.accuracy.max_abs_diff < 1e-5 and info.accuracy.mean_abs_diff <= info.accuracy.max_abs_diff
    assert set(info.accuracy.per_output) == {"p_now", "p_future", "va"}
    assert info.quantization is None and set(info.tools) == {"torch", "onnx", "onnxruntime"}


def test_a_broken_engine_folder_is_a_one_line_error(run_dir: Path, fp32_engine: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    broken.mkdir()
    raw = json.loads((fp32_engine / ENGINE_FILE).read_text())
    (broken / ENGINE_FILE).write_text(json.dumps({k: v for k, v in raw.items() if k != "model_sha256"}))
    with pytest.raises(EngineError, match=rf"{broken}.*missing model_sha256.*export the engine again"):
        load_engine(broken)
    (broken / ENGINE_FILE).write_text(json.dumps(raw))
    with pytest.raises(EngineError, match=rf"{broken}: missing visual_stem.onnx, visual_resnet.onnx, audio_encoder.onnx"):
        load_engine(broken)
    for name in ("visual_stem.onnx", "visual_resnet.onnx", "audio_encoder.onnx"):
        (broken / name).write_bytes(b"not a graph")
    with pytest.raises(EngineError, match=r"visual_stem.onnx: not a graph ONNX Runtime can load"):
        StreamingPredictor.from_run(run_dir, engine=broken)
    with pytest.raises(EngineError, match="not an engine folder"):
        StreamingPredictor.from_run(run_dir, engine=tmp_path)
    with pytest.raises(EngineError, match="NoSuchExecutionProvider is not installed"):
        StreamingPredictor.from_run(run_dir, engine=fp32_engine, providers=["NoSuchExecutionProvider"])


def test_an_engine_of_other_weights_is_refused(run_dir: Path, fp32_engine: Path, tmp_path: Path, capsys) -> None:
    other = random_run(tmp_path / "other", seed=1)
    with pytest.raises(EngineError, match=rf"^{fp32_engine}: exported from other weights.*its frontend too"):
        StreamingPredictor.from_run(other, engine=fp32_engine)
    wav = tmp_path / "a.wav"
    import soundfile as sf

    sf.write(wav, np.zeros((SAMPLES_PER_FRAME * 10, 2), np.float32), SAMPLE_RATE)
    code = main(["predict", "--checkpoint", str(other), "--audio", str(wav), "--out", str(tmp_path / "p.csv"),
                 "--engine", str(fp32_engine), "--no-progress"])  # fmt: skip
    error = capsys.readouterr().err.strip()
    assert code == 2 and len(error.splitlines()) == 1 and str(fp32_engine) in error and "other weights" in error
    assert main(["serve", "--checkpoint", str(other), "--engine", str(fp32_engine), "--port", "0"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and str(fp32_engine) in error and "other weights" in error


def test_serve_streams_every_client_through_the_engine(run_dir: Path, fp32_engine: Path) -> None:
    factory, info = predictor_factory(run_dir, engine=fp32_engine)
    first, second = factory(), factory()
    assert isinstance(first.frontend, OnnxFrontend) and second.frontend is first.frontend
    assert first.state is not second.state and info["model"]["backbone"] == "TalkNet"


def test_export_refusals_are_one_line_errors(run_dir: Path, tmp_path: Path, capsys) -> None:
    assert export(run_dir, tmp_path / "e", "--precision", "int8") == 2
    assert "--precision int8 needs --calibrate SHARDS" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    assert export(run_dir, tmp_path / "taken") == 2
    assert "exists and is not an engine folder" in capsys.readouterr().err
    torch.manual_seed(0)
    config = load_config("tiny", [*TINY, "backbone.name=cpc_resnet"])
    cpc = save_run(tmp_path / "cpc", build_model(config).eval(), config)
    assert export(cpc, tmp_path / "e") == 2
    assert "a CPCResNet run has none to export" in capsys.readouterr().err


# --- int8 on a trained run and real faces ------------------------------------------------


def grid_clip(clip: Path) -> dict[str, np.ndarray]:
    """A GRID clip's tracked face crops (75, 112, 112), face flags (75,) and 16 kHz audio (75·640,)."""
    frames = [frame for _, frame in TimelineStream(clip)][:CLIP_FRAMES]
    faces = list(iter_face_crops(frames))
    with av.open(str(clip)) as container:
        stream = container.streams.audio[0]
        rate = stream.rate
        blocks = [frame.to_ndarray().reshape(-1, frame.samples) for frame in container.decode(stream)]
    samples = np.concatenate(blocks, axis=1).astype(np.float32)
    samples = samples / 32768.0 if np.abs(samples).max() > 2 else samples
    audio = soxr.resample(samples.mean(axis=0), rate, SAMPLE_RATE).astype(np.float32)
    audio = np.pad(audio, (0, max(0, CLIP_FRAMES * SAMPLES_PER_FRAME - len(audio))))[: CLIP_FRAMES * SAMPLES_PER_FRAME]
    return {"faces": np.stack([f.crop for f in faces]), "present": np.array([f.present for f in faces]), "audio": audio}


def grid_session(clips: list[dict[str, np.ndarray]], order: list[int]) -> dict[str, np.ndarray]:
    """Speakers taking turns: in segment k speaker k % 2 says clip order[k] (its face and voice),
    the other one listens, silent, showing the face of the next clip."""
    n = CLIP_FRAMES * len(order)
    audio = np.zeros((2, n * SAMPLES_PER_FRAME), np.float32)
    faces = np.zeros((2, n, 112, 112), np.uint8)
    mask = np.zeros((n, 2), bool)
    va = np.zeros((n, 2), np.uint8)
    for k, index in enumerate(order):
        speaker, frames = k % 2, slice(k * CLIP_FRAMES, (k + 1) * CLIP_FRAMES)
        talking, listening = clips[index], clips[order[(k + 1) % len(order)]]
        audio[speaker, k * CLIP_FRAMES * SAMPLES_PER_FRAME : (k + 1) * CLIP_FRAMES * SAMPLES_PER_FRAME] = talking["audio"]
        faces[speaker, frames], mask[frames, speaker] = talking["faces"], talking["present"]
        faces[1 - speaker, frames], mask[frames, 1 - speaker] = listening["faces"], listening["present"]
        energy = np.sqrt((talking["audio"].reshape(CLIP_FRAMES, -1) ** 2).mean(axis=1))
        va[frames, speaker] = energy > 0.1 * energy.max()
    return {"audio": audio, "faces": faces, "mask": mask, "va": va}


@pytest.fixture(scope="module")
def grid_sessions(grid_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    clips = [grid_clip(path) for path in sorted(grid_dir.glob("*.mpg"))]
    if len(clips) < 4:
        pytest.skip("fewer than 4 GRID clips")
    return {"grid/s0": grid_session(clips, [0, 1, 2, 3]), "grid/s1": grid_session(clips, [2, 3, 1, 0])}


def train_tiny(sessions: dict[str, dict[str, np.ndarray]], steps: int, seed: int = 0) -> tuple[MMVAP, object]:
    """A tiny model trained on the sessions: BatchNorm statistics measured on them, then ``steps``
    AdamW steps on random 1 s windows (batch 2; the 3D stem over 112×112 faces is most of a step)."""
    torch.manual_seed(seed)
    config = load_config("tiny", TINY)
    model = build_model(config)
    arrays = list(sessions.values())
    with torch.no_grad():  # statistics of the real frames, as a pretrained frontend has them
        for norm in batchnorms(model):
            norm.reset_running_stats()
            norm.momentum = None  # cumulative average
            norm.train()
        for session in arrays:
            model.predict(torch.from_numpy(session["audio"])[None], torch.from_numpy(session["faces"])[None])
        for norm in batchnorms(model):
            norm.momentum = 0.1
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    rng, window, horizon = np.random.default_rng(seed), 25, model.codec.horizon_frames
    for _ in range(steps):
        batch = [(s, rng.integers(0, len(s["va"]) - window - horizon)) for s in arrays[:2]]
        audio = torch.stack([torch.from_numpy(s["audio"][:, t * SAMPLES_PER_FRAME : (t + window) * SAMPLES_PER_FRAME]) for s, t in batch])
        faces = torch.stack([torch.from_numpy(s["faces"][:, t : t + window]) for s, t in batch])
        va = torch.stack([torch.from_numpy(s["va"][t : t + window + horizon]).float() for s, t in batch])
        loss = compute_losses(model.predict(audio, faces), va, model.codec, config.loss)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model.eval(), config


def moment_counts(table: dict[str, np.ndarray]) -> dict[str, int]:
    rows = PredictionTable(25, table["p_now"], table["p_future"], table["va"], np.ones_like(table["va"], bool))
    counts: dict[str, int] = {}
    for moment in predicted_moments(rows, dict.fromkeys(EVENT_TYPES, FIXED_THRESHOLD)):
        counts[moment.kind] = counts.get(moment.kind, 0) + 1
    return counts


def test_int8_engine_on_a_trained_run_and_real_faces(grid_sessions, tmp_path: Path) -> None:
    shards = tmp_path / "shards"
    write_session_shards(shards, {sid: (arrays, "en") for sid, arrays in grid_sessions.items()})
    model, config = train_tiny(grid_sessions, steps=60)
    run_dir = save_run(tmp_path / "run", model, config)
    engine = tmp_path / "int8"
    # The speed rule keeps a part fp32 when int8 is slower by more than a margin. This tiny ResNet's
    # int8 per-call overhead (~1 ms) sat at the default 1 ms margin on a loaded 2-core machine; 5 ms
    # keeps the decision about accuracy here and still refuses the stem's slow int8 3D convolution.
    assert export(run_dir, engine, "--precision", "int8", "--calibrate", str(shards), "--check-frames", "150",
                  "--calibration-frames", "200", "--max-int8-slowdown-ms", "5") == 0
    info = load_engine(engine)
    assert info.precision == "int8" and info.quantization["format"] == "QDQ"
    assert info.quantization["max_slowdown_ms"] == "5.0"
    assert info.calibration.sessions == ["grid/s0"] and info.calibration.held_out_sessions == ["grid/s1"]
    assert (info.calibration.frames, info.calibration.held_out_frames) == (200, 150)
    resnet, stem = info.part("visual_resnet"), info.part("visual_stem")
    assert resnet.precision == "int8" and resnet.file == "visual_resnet.int8.onnx" and resnet.int8_cosine >= 0.999
    assert stem.int8_cosine is not None and stem.note.startswith("int8" if stem.precision == "int8" else "kept fp32")
    audio = info.part("audio_encoder")  # its cosine is of the streamed outputs, int8 errors carried in its state
    assert audio.int8_cosine is not None and audio.note.startswith("int8" if audio.precision == "int8" else "kept fp32")
    assert (audio.precision == "int8") == (audio.int8_cosine >= 0.999 and audio.file == "audio_encoder.int8.onnx")
    assert info.accuracy.frames == 150 and info.accuracy.max_abs_diff <= 0.03
    # a minute of real faces: s1 (held out) and s0 in turns
    order = [grid_sessions[sid] for sid in ("grid/s1", "grid/s0", "grid/s1", "grid/s0", "grid/s1")]
    session = {"audio": np.concatenate([s["audio"] for s in order], axis=1),
               "faces": np.concatenate([s["faces"] for s in order], axis=1),
               "mask": np.concatenate([s["mask"] for s in order]).T}  # fmt: skip
    expected = streamed(StreamingPredictor.from_run(run_dir), session)
    got = streamed(StreamingPredictor.from_run(run_dir, engine=engine), session)
    diffs = np.concatenate([np.abs(got[key] - expected[key]).ravel() for key in expected])
    assert diffs.max() <= 0.03 and diffs.mean() <= 0.005, (diffs.max(), diffs.mean())
    want, have = moment_counts(expected), moment_counts(got)
    assert want and set(want) == set(have)
    for kind, count in want.items():
        assert abs(have[kind] - count) <= 0.1 * count, (kind, want, have)
