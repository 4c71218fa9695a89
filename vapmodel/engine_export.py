"""``vapmodel export --format onnx``: a run's per-frame frontend (and TalkNet's audio encoder,
with its stream state as graph inputs and outputs) as ONNX graphs, fp32 or int8.

Steps: the run's streaming copy (BatchNorms folded, :func:`vapmodel.stream.prepare_model`)
gives the graphs (``torch.onnx.export``); for int8 each graph is quantized statically
(ONNX Runtime's ``quantize_static``: QDQ, per-channel int8 weights, uint8 activations,
min-max ranges) on real face crops and audio read from built shards; a graph whose int8 output
strays from its fp32 output on held-out frames (cosine below :data:`MIN_INT8_COSINE`),
or whose int8 form is slower, stays fp32, and ``engine.json`` says so. Finally the engine and the torch model stream
the held-out frames side by side and the largest and mean differences of their outputs
are recorded (:class:`~vapmodel.engine.Accuracy`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from vapdata.constants import CROP_SIZE, NO_FACE_GREY, SAMPLES_PER_FRAME
from vapdata.fsutil import atomic_write_bytes
from vapdata.shards import file_sha256
from vapmodel.backbones.streaming import StepState, run_layer
from vapmodel.backbones.talknet import FACE_MEAN, FACE_STD, TalkNet
from vapmodel.engine import (
    AUDIO_PART,
    ENGINE_FILE,
    STEM_TAIL_FRAMES,
    TALKNET_FRONTEND,
    Accuracy,
    Calibration,
    EngineError,
    EngineInfo,
    PartInfo,
    audio_encoder_state,
    model_sha256,
    open_frontend,
    ort_session,
    run_audio_steps,
)
from vapmodel.model import MMVAP
from vapmodel.runs import load_run, weights_file

__all__ = ["MIN_INT8_COSINE", "OPSET", "CalibrationFrames", "export_engine", "random_frames", "read_calibration_frames",
           "write_graphs"]

OPSET = 17
MIN_INT8_COSINE = 0.999  # a graph whose int8 output is less alike its fp32 output stays fp32
# ... and so does one whose int8 form is slower by more than this (ONNX Runtime's CPU provider has
# no fast int8 3D convolution: TalkNet's stem); smaller differences are per-call overhead of tiny graphs
MAX_INT8_SLOWDOWN_MS = 1.0
CLIP_FRAMES = 4  # frames per face in one calibration sample of the stem
QUANTIZATION = {"method": "static", "format": "QDQ", "weights": "int8 per channel", "activations": "uint8",
                "calibration": "minmax", "min_cosine": str(MIN_INT8_COSINE)}  # fmt: skip
# ops quantized per graph: the BatchNorms after the ResNet's residual sums stay float (as fast, more accurate)
PART_OPS = {"visual_stem": ["Conv", "MaxPool"], "visual_resnet": ["Conv", "Add", "AveragePool", "MaxPool"],
            AUDIO_PART: ["Conv", "Add"]}


@dataclass
class CalibrationFrames:
    """Consecutive frames of built sessions: audio (2, 640·n), faces (2, n, 112, 112) (absent mid-grey), mask (2, n)."""

    sessions: list[str]
    audio: np.ndarray
    faces: np.ndarray
    mask: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.faces.shape[1]


# --------------------------------------------------------------------------- the graphs


class StemStep(nn.Module):
    """TalkNet's 3D stem as a stateless step: faces (N, T, 112, 112) in 0–255 and the
    normalised input tail (N, 1, 4, 112, 112) → maps (N·T, C, 28, 28) and the new tail.

    The tail replaces the causal zero padding in time (zeros: a stream's start), so the
    convolution is valid in time; the BatchNorm is already folded into its weights."""

    def __init__(self, frontend3d: nn.Sequential) -> None:
        super().__init__()
        conv, pool = frontend3d[0], frontend3d[3]
        self.conv = conv
        self.padding = (0, *conv.padding[1:])
        self.pool = (pool.kernel_size, pool.stride, pool.padding)

    def forward(self, faces: Tensor, tail: Tensor) -> tuple[Tensor, Tensor]:
        x = ((faces / 255.0 - FACE_MEAN) / FACE_STD).unsqueeze(1)
        joined = torch.cat([tail, x], dim=2)
        maps = F.relu(F.conv3d(joined, self.conv.weight, self.conv.bias, self.conv.stride, self.padding))
        maps = F.max_pool3d(maps, *self.pool)
        return maps.transpose(1, 2).flatten(0, 1), joined[:, :, -STEM_TAIL_FRAMES:]


class AudioEncoderStep(nn.Module):
    """TalkNet's audio encoder as a stateless step of one video frame: MFCCs (N, 4, 13) and its
    state entries (in the order of :func:`~vapmodel.engine.audio_encoder_state`) → its output
    (N, 1, C) and the new entries. The encoder's own streaming code, its state passed in and out."""

    def __init__(self, encoder: nn.Module, keys: list[str]) -> None:
        super().__init__()
        self.encoder = encoder
        self.keys = keys

    def forward(self, mfcc: Tensor, *entries: Tensor) -> tuple[Tensor, ...]:
        carry = StepState(dict(zip(self.keys, entries)))
        audio = run_layer(self.encoder, mfcc, carry)
        return (audio, *(carry.after[key] for key in self.keys))


def audio_graph(model: MMVAP) -> tuple[nn.Module, tuple[Tensor, ...], list[str], list[str], dict]:
    """The audio encoder's step to export: traced one frame after a stream's start, every
    squeeze-excitation window's length a dynamic axis (so the graph holds as they grow)."""
    start = audio_encoder_state(model.backbone, 2)
    keys = list(start)
    step = AudioEncoderStep(model.backbone.model.audioEncoder, keys).eval()
    mfcc = model.backbone.trunk_features(torch.zeros(2, SAMPLES_PER_FRAME), 1)["mfcc"]
    with torch.no_grad():
        entries = step(mfcc, *start.values())[1:]
    dynamic: dict[str, dict[int, str]] = {"mfcc": {0: "n"}, "audio_frames": {0: "n"}}
    for index, (key, value) in enumerate(start.items()):
        axes = {0: "n", value.dim() - 1: f"frames{index}"} if value.shape[-1] == 0 else {0: "n"}
        dynamic[key] = dynamic[f"{key}/next"] = axes
    return step, (mfcc, *entries), ["mfcc", *keys], ["audio_frames", *(f"{key}/next" for key in keys)], dynamic


def stream_audio_graph(graph: Path, model: MMVAP, frames: CalibrationFrames) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    """The audio encoder's graph streamed over the frames from a stream's start, its own state
    carried: the inputs of every step (MFCCs and the state before it) and its outputs."""
    mfcc = model.backbone.trunk_features(torch.from_numpy(frames.audio), frames.n_frames)["mfcc"].numpy()
    state = {key: value.numpy() for key, value in audio_encoder_state(model.backbone, 2).items()}
    steps = list(run_audio_steps(ort_session(graph), mfcc, state))
    return [inputs for inputs, _, _ in steps], [output for _, output, _ in steps]


def streamed_audio_outputs(graph: Path, model: MMVAP, frames: CalibrationFrames) -> list[np.ndarray]:
    """The audio encoder graph's outputs streamed over the frames (int8 errors carried in its state count)."""
    return stream_audio_graph(graph, model, frames)[1]


def spread(samples: list, limit: int) -> list:
    """Up to ``limit`` of the samples, evenly spread (the first and the last included)."""
    return [samples[i] for i in np.linspace(0, len(samples) - 1, min(limit, len(samples))).round().astype(int)]


def talknet_graphs(model: MMVAP) -> dict[str, tuple[nn.Module, tuple[Tensor, ...], list[str], list[str], dict]]:
    """The modules to export of a prepared TalkNet model: name → (module, example inputs,
    input names, output names, dynamic axes)."""
    frontend = model.backbone.model.visualFrontend
    faces = torch.full((2, 1, CROP_SIZE, CROP_SIZE), float(NO_FACE_GREY))
    tail = torch.zeros((2, 1, STEM_TAIL_FRAMES, CROP_SIZE, CROP_SIZE))
    stem = StemStep(frontend.frontend3D).eval()
    with torch.no_grad():
        maps = stem(faces, tail)[0]
    return {
        "visual_stem": (stem, (faces, tail), ["faces", "tail"], ["maps", "new_tail"],
                        {"faces": {0: "n", 1: "t"}, "tail": {0: "n"}, "maps": {0: "nt"}, "new_tail": {0: "n"}}),
        "visual_resnet": (frontend.resnet, (maps,), ["maps"], ["visual"], {"maps": {0: "nt"}, "visual": {0: "nt"}}),
        AUDIO_PART: audio_graph(model),
    }  # fmt: skip


def export_graph(module: nn.Module, example: tuple[Tensor, ...], names: tuple[list[str], list[str]],
                 dynamic: dict, path: Path) -> None:
    """One module as an fp32 ONNX graph (TorchScript-based exporter, constants folded)."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation notes
        torch.onnx.export(module, example, str(path), dynamo=False, opset_version=OPSET, input_names=names[0],
                          output_names=names[1], dynamic_axes=dynamic, do_constant_folding=True)  # fmt: skip


# --------------------------------------------------------------------------- calibration data


def read_calibration_frames(shards: Path, session_ids: list[str], limit: int) -> CalibrationFrames:
    """Up to ``limit`` consecutive frames of the given built sessions, in order."""
    from vapmodel.predict import shard_source

    audio, faces, mask = [], [], []
    for session_id in session_ids:
        for frame in shard_source(shards, session_id).frames:
            if len(faces) >= limit:
                break
            present = np.asarray(frame.mask, bool)
            crops = np.where(present[:, None, None], frame.faces, np.uint8(NO_FACE_GREY))
            audio.append(frame.audio)
            faces.append(crops)
            mask.append(present)
    if not faces:
        raise EngineError(f"{shards}: sessions {', '.join(session_ids)} hold no frames")
    return CalibrationFrames(list(session_ids), np.concatenate(audio, axis=1), np.stack(faces, 1), np.stack(mask, 1))


def split_sessions(shards: Path, count: int) -> tuple[list[str], list[str]]:
    """The first ``count`` sessions of the shards' index: all but the last calibrate, the last is held out
    (a single session does both: its first half calibrates, its second half is held out)."""
    from vapdata.index import read_index

    try:
        ids = sorted(entry.id for entry in read_index(shards))[:count]
    except FileNotFoundError as error:
        raise EngineError(f"--calibrate {shards}: {error}") from None
    if not ids:
        raise EngineError(f"--calibrate {shards}: the index lists no sessions")
    return (ids[:-1], ids[-1:]) if len(ids) > 1 else (ids, ids)


def random_frames(n_frames: int, seed: int = 0) -> CalibrationFrames:
    """Random audio and crops, when no shards are given (an fp32 engine is still measured)."""
    rng = np.random.default_rng(seed)
    audio = rng.uniform(-0.3, 0.3, (2, n_frames * SAMPLES_PER_FRAME)).astype(np.float32)
    faces = rng.integers(0, 256, (2, n_frames, CROP_SIZE, CROP_SIZE), dtype=np.uint8)
    return CalibrationFrames(["random"], audio, faces, np.ones((2, n_frames), bool))


def stem_samples(frames: CalibrationFrames, limit: int) -> list[dict[str, np.ndarray]]:
    """Stem inputs: clips of CLIP_FRAMES frames of both faces, each with its normalised 4-frame tail."""
    faces = frames.faces.astype(np.float32)
    normalised = (faces / 255.0 - FACE_MEAN) / FACE_STD
    samples = []
    for start in range(0, frames.n_frames - STEM_TAIL_FRAMES - CLIP_FRAMES + 1, CLIP_FRAMES):
        clip = start + STEM_TAIL_FRAMES
        samples.append({"faces": faces[:, clip : clip + CLIP_FRAMES],
                        "tail": np.ascontiguousarray(normalised[:, None, start:clip])})  # fmt: skip
    return spread(samples, limit)  # over the frames


class _Samples:
    """An ``onnxruntime.quantization.CalibrationDataReader`` over a list of input dicts."""

    def __init__(self, samples: list[dict[str, np.ndarray]]) -> None:
        self._iter = iter(samples)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._iter, None)


# --------------------------------------------------------------------------- quantization


def quantize_part(name: str, fp32: Path, out: Path, calibration: list[dict[str, np.ndarray]]) -> None:
    """Static int8 QDQ quantization of one graph with per-channel weights, calibrated on ``calibration``."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    prepared = out.with_suffix(".pre.onnx")
    # the audio encoder's windows have dynamic lengths that symbolic shape inference would fix
    quant_pre_process(str(fp32), str(prepared), skip_symbolic_shape=name == AUDIO_PART)
    quantize_static(str(prepared), str(out), _Samples(calibration), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax, op_types_to_quantize=PART_OPS[name])  # fmt: skip
    prepared.unlink()


def cosine(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    """Cosine similarity of two lists of arrays, taken as one vector each."""
    x, y = np.concatenate([v.ravel() for v in a]).astype(np.float64), np.concatenate([v.ravel() for v in b]).astype(np.float64)
    return float(x @ y / max(np.linalg.norm(x) * np.linalg.norm(y), 1e-30))


def run_part(path: Path, samples: list[dict[str, np.ndarray]]) -> list[np.ndarray]:
    """The first output of a graph for each sample."""
    session = ort_session(path)
    return [session.run(None, sample)[0] for sample in samples]


# --------------------------------------------------------------------------- measuring


def streamed(predictor, frames: CalibrationFrames, chunk: int = 25, progress: bool = False) -> dict[str, np.ndarray]:
    """p_now, p_future and va (n, 2) of ``frames`` streamed through ``predictor`` in chunks of ``chunk`` frames."""
    rows: dict[str, list[np.ndarray]] = {"p_now": [], "p_future": [], "va": []}
    predictor.reset()
    for start in tqdm(range(0, frames.n_frames, chunk), desc="measure", unit="chunk", disable=not progress):
        end = min(start + chunk, frames.n_frames)
        out = predictor.steps(frames.audio[:, start * SAMPLES_PER_FRAME : end * SAMPLES_PER_FRAME],
                              frames.faces[:, start:end], frames.mask[:, start:end])  # fmt: skip
        for key in rows:
            rows[key].append(getattr(out, key))
    return {key: np.concatenate(value) for key, value in rows.items()}


def compare(reference: dict[str, np.ndarray], engine: dict[str, np.ndarray]) -> Accuracy:
    """Largest and mean absolute differences of the engine's outputs to the reference's."""
    diffs = {key: np.abs(engine[key].astype(np.float64) - reference[key]) for key in reference}
    every = np.concatenate([d.ravel() for d in diffs.values()])
    return Accuracy(len(reference["p_now"]), float(every.max()), float(every.mean()),
                    {key: float(d.max()) for key, d in diffs.items()})  # fmt: skip


# --------------------------------------------------------------------------- the command's work


def export_engine(
    run_dir: Path,
    out_dir: Path,
    precision: str = "fp32",
    calibrate: Path | None = None,
    weights: str = "best",
    sessions: int = 4,
    calibration_frames: int = 400,
    check_frames: int = 750,
    progress: bool = True,
    max_slowdown_ms: float | None = None,
) -> EngineInfo:
    """Export the run's per-frame frontend to ``out_dir`` (a new folder, or an engine folder
    replaced as a whole) and measure it; returns what ``engine.json`` records."""
    from vapmodel.stream import StreamingPredictor, prepare_model

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    max_slowdown_ms = MAX_INT8_SLOWDOWN_MS if max_slowdown_ms is None else max_slowdown_ms
    if precision == "int8" and calibrate is None:
        raise EngineError("--precision int8 needs --calibrate SHARDS: built shards whose real face crops calibrate it")
    _check_out_dir(out_dir)
    model, _, _ = load_run(run_dir, weights)
    if not isinstance(model.backbone, TalkNet):
        raise EngineError(f"{run_dir}: engines export TalkNet's per-frame visual frontend; a "
                          f"{type(model.backbone).__name__} run has none to export (stream it with torch)")  # fmt: skip
    prepared = prepare_model(model)
    calibration, held_out = _frames(calibrate, sessions, calibration_frames, check_frames)
    with tempfile.TemporaryDirectory(prefix=f".{out_dir.name}.", dir=out_dir.parent) as tmp:
        folder = Path(tmp) / "engine"
        folder.mkdir()
        parts = write_graphs(prepared, folder, precision, calibration, held_out, progress, max_slowdown_ms)
        frontend = open_frontend(folder, parts, prepared.backbone)
        reference = streamed(StreamingPredictor(prepared), held_out)
        accuracy = compare(reference, streamed(StreamingPredictor(prepared, frontend=frontend), held_out, progress=progress))
        info = EngineInfo(
            engine_format="onnx", precision=precision, opset=OPSET, backbone=type(model.backbone).__name__,
            frontend=TALKNET_FRONTEND, run=str(run_dir), weights=weights,
            weights_sha256=file_sha256(weights_file(run_dir, weights)), model_sha256=model_sha256(model),
            frontend_sha256=model_sha256(model, TALKNET_FRONTEND), parts=parts,
            calibration=Calibration(None if calibrate is None else str(calibrate), calibration.sessions,
                                    calibration.n_frames, held_out.sessions, held_out.n_frames),
            accuracy=accuracy, tools=_tools(),
            quantization={**QUANTIZATION, "max_slowdown_ms": str(max_slowdown_ms)} if precision == "int8" else None,
        )  # fmt: skip
        atomic_write_bytes(folder / ENGINE_FILE, (json.dumps(info.to_dict(), indent=2) + "\n").encode())
        if out_dir.exists():
            shutil.rmtree(out_dir)
        folder.rename(out_dir)
    return info


def _check_out_dir(out_dir: Path) -> None:
    """``--out`` must be new, empty, or an engine folder (which is replaced)."""
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / ENGINE_FILE).is_file())):
        raise EngineError(f"--out {out_dir} exists and is not an engine folder: give a new folder")
    out_dir.parent.mkdir(parents=True, exist_ok=True)


def _frames(calibrate: Path | None, sessions: int, limit: int, check: int) -> tuple[CalibrationFrames, CalibrationFrames]:
    """The calibration frames and the held-out frames (random ones without shards)."""
    if calibrate is None:
        return random_frames(limit, seed=0), random_frames(check, seed=1)
    calibrating, held_out_ids = split_sessions(calibrate, sessions)
    if calibrating == held_out_ids:  # one session: its first part calibrates, the rest is held out
        both = read_calibration_frames(calibrate, calibrating, limit + check)
        cut = min(limit, both.n_frames // 2)
        return (_slice(both, 0, cut), _slice(both, cut, both.n_frames))
    return read_calibration_frames(calibrate, calibrating, limit), read_calibration_frames(calibrate, held_out_ids, check)


def _slice(frames: CalibrationFrames, start: int, end: int) -> CalibrationFrames:
    return CalibrationFrames(frames.sessions, frames.audio[:, start * SAMPLES_PER_FRAME : end * SAMPLES_PER_FRAME],
                             frames.faces[:, start:end], frames.mask[:, start:end])  # fmt: skip


def write_graphs(model: MMVAP, folder: Path, precision: str, calibration: CalibrationFrames,
                 held_out: CalibrationFrames, progress: bool = False,
                 max_slowdown_ms: float = MAX_INT8_SLOWDOWN_MS) -> list[PartInfo]:
    """Export every graph of a prepared TalkNet model into ``folder``; for int8 quantize each
    (calibrated on ``calibration``) and keep it only where it stays close to fp32 on ``held_out``
    and is not slower by more than ``max_slowdown_ms``."""
    parts, limit = [], max(1, calibration.n_frames // CLIP_FRAMES)
    calibrating = stem_samples(calibration, limit)
    checking = stem_samples(held_out, limit=16)
    graphs = talknet_graphs(model).items()
    for name, (module, example, inputs, outputs, dynamic) in tqdm(graphs, desc="graphs", unit="graph", disable=not progress):
        fp32 = folder / f"{name}.onnx"
        export_graph(module, example, (inputs, outputs), dynamic, fp32)
        part = PartInfo(name, fp32.name, "fp32", inputs, outputs, "fp32 asked for", None)
        if precision == "int8":
            compared = None
            if name == AUDIO_PART:  # inputs: streamed frames' MFCCs with the state before each; checked streamed
                calibrating = spread(stream_audio_graph(fp32, model, calibration)[0], limit)
                checking = spread(stream_audio_graph(fp32, model, held_out)[0], 16)
                compared = partial(streamed_audio_outputs, model=model, frames=held_out)
            part = _int8_or_fp32(name, folder, part, calibrating, checking, compared, max_slowdown_ms)
        parts.append(part)
        if name == "visual_stem":  # the next graph's calibration and check inputs are this graph's outputs
            calibrating = [{"maps": m} for m in run_part(folder / part.file, calibrating)]
            checking = [{"maps": m} for m in run_part(folder / part.file, checking)]
    return parts


def _int8_or_fp32(name: str, folder: Path, part: PartInfo, calibrating: list[dict[str, np.ndarray]],
                  checking: list[dict[str, np.ndarray]],
                  outputs: Callable[[Path], list[np.ndarray]] | None = None,
                  max_slowdown_ms: float = MAX_INT8_SLOWDOWN_MS) -> PartInfo:
    """Quantize one graph and keep the int8 version where it is as accurate (cosine of its
    held-out ``outputs``, default its first output on ``checking``) and not slower (the last
    held-out sample, one thread) than fp32; otherwise fp32, the reason recorded."""
    fp32, int8 = folder / part.file, folder / f"{name}.int8.onnx"
    quantize_part(name, fp32, int8, calibrating)
    outputs = outputs or partial(run_part, samples=checking)
    similarity = cosine(outputs(fp32), outputs(int8))
    fp32_ms, int8_ms = graph_ms(fp32, checking[-1]), graph_ms(int8, checking[-1])
    measured = f"held-out cosine to fp32 {similarity:.5f}, {int8_ms:.2f} ms against fp32 {fp32_ms:.2f} ms per sample"
    if similarity < MIN_INT8_COSINE:
        keep, note = fp32, f"kept fp32: int8 loses accuracy ({measured}; cosine < {MIN_INT8_COSINE})"
    elif int8_ms > fp32_ms + max_slowdown_ms:
        keep, note = fp32, f"kept fp32: int8 is slower ({measured})"
    else:
        keep, note = int8, f"int8 ({measured})"
    (int8 if keep is fp32 else fp32).unlink()
    return PartInfo(name, keep.name, "int8" if keep is int8 else "fp32", part.inputs, part.outputs, note, similarity)


def graph_ms(path: Path, sample: dict[str, np.ndarray], repeats: int = 7) -> float:
    """Median CPU milliseconds of one run of a graph on one thread (after a warm-up run)."""
    session = ort_session(path)
    session.run(None, sample)
    times = []
    for _ in range(repeats):
        start = time.thread_time()
        session.run(None, sample)
        times.append((time.thread_time() - start) * 1000.0)
    return float(np.median(times))


def _tools() -> dict[str, str]:
    import onnx
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}
