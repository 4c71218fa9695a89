"""Exported inference engines: a backbone's per-frame frontend as ONNX graphs run by ONNX Runtime.

An engine folder (written by ``vapmodel export --format onnx``, see
:mod:`vapmodel.engine_export`) holds the graphs of a run's per-frame frontend and an
``engine.json`` (:class:`EngineInfo`): the precision of each graph, the opset, the
hashes of the run's weights it was exported from, the calibration sessions and the
distance to the torch model measured at export time.

For TalkNet the frontend is the visual 3D stem and the ResNet-18 of each face, about
half of a frame's cost: ``visual_stem.onnx`` (faces 0–255 and the stem's input tail in,
the stem's maps and the new tail out: the stream state is a graph input and output, so
the graph itself is stateless) and ``visual_resnet.onnx`` (maps in, one vector per face
and frame out). ``audio_encoder.onnx`` is the first trunk layer, the audio SE-ResNet of
one video frame's four MFCC frames, with its stream state as graph inputs and outputs
named by their state keys: every convolution's input tail (fixed shapes) and every
squeeze-excitation window (0 frames at a stream's start, growing to their cap: a dynamic
axis). :class:`OnnxFrontend` runs them as the frontend step of a stream
(``StreamingPredictor(model, frontend=...)``), taking the MFCCs too; the rest of the
temporal trunk, the inter-speaker stage and the heads stay in torch. The same graphs run under any ONNX Runtime execution
provider (CPU by default; CUDA, TensorRT, or an ARM board's where installed).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from vapdata.constants import CROP_SIZE, SAMPLES_PER_FRAME
from vapdata.errors import InputError
from vapdata.records import Record
from vapmodel.backbones.streaming import State, StepState, run_layer
from vapmodel.backbones.talknet import MFCC_PER_FRAME
from vapmodel.runs import tensors_sha256

__all__ = [
    "ENGINE_FILE",
    "PRECISIONS",
    "Accuracy",
    "Calibration",
    "EngineError",
    "EngineInfo",
    "OnnxFrontend",
    "PartInfo",
    "audio_encoder_state",
    "load_engine",
    "model_sha256",
    "open_frontend",
    "ort_session",
    "run_engine",
]

ENGINE_FILE = "engine.json"
PRECISIONS = ("fp32", "int8")
DEFAULT_PROVIDERS = ("CPUExecutionProvider",)
TALKNET_FRONTEND = "backbone.model.visualFrontend"  # the MM-VAP module path an engine replaces
STEM_TAIL_FRAMES = 4  # the 3D stem's 5-frame kernel: 4 frames of past
AUDIO_PART = "audio_encoder"  # the graph of TalkNet's audio encoder (optional in an engine folder)


class EngineError(InputError, ValueError):
    """An engine folder that cannot be used (missing, malformed, or for another run); the message names it."""


# --------------------------------------------------------------------------- engine.json


@dataclass(frozen=True)
class PartInfo(Record):
    """One exported graph: its file, its precision and why."""

    name: str  # visual_stem, visual_resnet, audio_encoder
    file: str  # the .onnx file inside the engine folder
    precision: str  # fp32 or int8
    inputs: list[str]
    outputs: list[str]
    note: str  # why this precision (the measured int8 accuracy, or fp32 asked for)
    int8_cosine: float | None  # held-out cosine of the int8 graph's output to fp32's (None: not tried)

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"part {self.name}: precision {self.precision!r} is not one of {', '.join(PRECISIONS)}")
        if Path(self.file).name != self.file or not self.file.endswith(".onnx"):
            raise ValueError(f"part {self.name}: file {self.file!r} must be an .onnx file name inside the folder")


@dataclass(frozen=True)
class Calibration(Record):
    """Which real frames calibrated the int8 graphs and which, held out, measured the engine."""

    shards: str | None  # None: no shards given (fp32 only; measured on random frames)
    sessions: list[str]
    frames: int
    held_out_sessions: list[str]
    held_out_frames: int


@dataclass(frozen=True)
class Accuracy(Record):
    """The engine against the torch model, streamed over the held-out frames at export time."""

    frames: int
    max_abs_diff: float  # over p_now, p_future and va of both speakers
    mean_abs_diff: float
    per_output: dict[str, float]  # largest difference of each output


@dataclass(frozen=True)
class EngineInfo(Record):
    """``engine.json``: what an engine folder holds and what it was measured to do."""

    VERSION_KEY: ClassVar[str] = "format_version"
    VERSION: ClassVar[int] = 1
    UPGRADE_HINT: ClassVar[str] = "export the engine again with `vapmodel export`"

    engine_format: str  # onnx
    precision: str  # what was asked: fp32, or int8 (some parts may stay fp32: see parts)
    opset: int
    backbone: str  # class name of the run's backbone
    frontend: str  # the module path of the model the graphs replace
    run: str  # the run directory it was exported from (as given)
    weights: str  # best or last
    weights_sha256: str  # of the weights file it was exported from (provenance)
    model_sha256: str  # of all the model's tensors (model_sha256()): what a run must match
    frontend_sha256: str  # of the exported module's tensors
    parts: list[PartInfo]
    calibration: Calibration
    accuracy: Accuracy
    quantization: dict[str, str] | None  # int8 settings (None for fp32)
    tools: dict[str, str]  # torch, onnx, onnxruntime versions
    format_version: int = 1

    def __post_init__(self) -> None:
        if self.engine_format != "onnx":
            raise ValueError(f"engine_format {self.engine_format!r}: this tool runs onnx engines")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision {self.precision!r} is not one of {', '.join(PRECISIONS)}")
        for name in ("weights_sha256", "model_sha256", "frontend_sha256"):
            if not re.fullmatch(r"[0-9a-f]{64}", getattr(self, name)):
                raise ValueError(f"{name} must be a sha256 hex digest")

    def part(self, name: str) -> PartInfo:
        return next(part for part in self.parts if part.name == name)


# --------------------------------------------------------------------------- hashes


def model_sha256(model: torch.nn.Module, prefix: str = "") -> str:
    """sha256 of the tensors of ``model`` (under the module path ``prefix``, if given)
    (:func:`~vapmodel.runs.tensors_sha256`)."""
    return tensors_sha256((name, tensor) for name, tensor in sorted(model.state_dict().items())
                          if not prefix or name.startswith(prefix + "."))  # fmt: skip


# --------------------------------------------------------------------------- runtime


def ort_session(path: Path, threads: int = 1, providers: Sequence[str] | None = None) -> Any:
    """An ONNX Runtime session of one graph on ``threads`` intra-op threads and the given providers."""
    import onnxruntime as ort
    from onnxruntime.capi.onnxruntime_pybind11_state import (
        Fail,
        InvalidGraph,
        InvalidProtobuf,
        NoSuchFile,
    )

    providers = list(providers or DEFAULT_PROVIDERS)
    available = ort.get_available_providers()
    missing = [p for p in providers if p not in available]
    if missing:
        raise EngineError(f"execution provider {', '.join(missing)} is not installed here "
                          f"(onnxruntime {ort.__version__} has {', '.join(available)})")  # fmt: skip
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), options, providers=providers)
    except (Fail, InvalidGraph, InvalidProtobuf, NoSuchFile) as error:  # a damaged or foreign graph file
        raise EngineError(f"{path}: not a graph ONNX Runtime can load ({str(error).splitlines()[0]}); "
                          "export the engine again") from None  # fmt: skip


@dataclass
class OnnxFrontend:
    """TalkNet's per-frame visual frontend (and audio encoder) through ONNX Runtime: the
    frontend step of a stream.

    ``(inputs, state) -> (outputs, frontend_state)`` as the torch frontend step: ``inputs``
    ``{"faces": (N, T, 112, 112)}`` (0–255), ``outputs`` ``{"visual": (N, T, C)}``; the
    state holds the stem's input tail under ``state_key`` (absent: zeros, a new stream).
    With an ``audio`` graph the step also takes the trunk's ``mfcc`` (N, 4T, 13) and gives
    ``audio_frames`` (N, T, C), the audio encoder's output, one video frame per graph run;
    its state entries start as ``audio_state`` (shapes without N). Sessions are
    thread-safe: one instance serves every stream of a server.
    """

    stem: Any  # onnxruntime.InferenceSession
    resnet: Any
    state_key: str
    tail_shape: tuple[int, ...] = field(default=(1, STEM_TAIL_FRAMES, CROP_SIZE, CROP_SIZE))  # per face, without N
    audio: Any = None  # the audio encoder's session, or None (the audio encoder runs in torch)
    audio_state: dict[str, tuple[int, ...]] = field(default_factory=dict)  # its entries at a stream's start

    @property
    def trunk_inputs(self) -> tuple[str, ...]:
        """The trunk features this step takes (see :data:`vapmodel.frontend.FrontendStep`)."""
        return () if self.audio is None else ("mfcc",)

    def __call__(self, inputs: Mapping[str, Tensor], state: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], State]:
        faces = inputs["faces"]
        n, frames = faces.shape[:2]
        tail = state.get(self.state_key)
        tail_np = np.zeros((n, *self.tail_shape), np.float32) if tail is None else _numpy(tail)
        maps, new_tail = self.stem.run(None, {"faces": _numpy(faces), "tail": tail_np})
        (visual,) = self.resnet.run(None, {"maps": maps})
        outputs = {"visual": torch.from_numpy(visual).view(n, frames, -1).to(faces.device)}
        entries = {self.state_key: torch.from_numpy(new_tail).to(faces.device)}
        if self.audio is not None:
            audio, audio_entries = self._audio_frames(_numpy(inputs["mfcc"]), state)
            outputs["audio_frames"] = audio.to(faces.device)
            entries.update({key: value.to(faces.device) for key, value in audio_entries.items()})
        return outputs, entries

    def _audio_frames(self, mfcc: np.ndarray, state: Mapping[str, Tensor]) -> tuple[Tensor, State]:
        """The audio encoder over the MFCCs (N, 4T, 13), one video frame per graph run."""
        n = mfcc.shape[0]
        values = {key: _numpy(state[key]) if key in state else np.zeros((n, *shape), np.float32)
                  for key, shape in self.audio_state.items()}  # fmt: skip
        frames, after = [], values
        for _, out, after in run_audio_steps(self.audio, mfcc, values):  # noqa: B007 (after: the last state)
            frames.append(out)
        return torch.from_numpy(np.concatenate(frames, axis=1)), {k: torch.from_numpy(v) for k, v in after.items()}


def run_audio_steps(session: Any, mfcc: np.ndarray, state: dict[str, np.ndarray]
                    ) -> Iterator[tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]]:
    """The exported audio encoder over MFCCs (N, 4T, 13), one video frame per graph run, its
    state carried: (the run's inputs, its output, the state after it) per frame."""
    for start in range(0, mfcc.shape[1], MFCC_PER_FRAME):
        inputs = {"mfcc": mfcc[:, start : start + MFCC_PER_FRAME], **state}
        out, *new = session.run(None, inputs)
        state = dict(zip(state, new))
        yield inputs, out, state


def audio_encoder_state(backbone: torch.nn.Module, n: int = 1) -> State:
    """TalkNet's audio encoder state at a stream's start as explicit arrays (the graph inputs of
    its exported step): each convolution's input tail as zeros of its fixed shape, each
    squeeze-excitation window with 0 frames (the entries that grow from one step to the next)."""
    encoder = backbone.model.audioEncoder
    mfcc = backbone.trunk_features(torch.zeros(n, SAMPLES_PER_FRAME), 1)["mfcc"]
    first = StepState({})
    with torch.no_grad():
        run_layer(encoder, mfcc, first)
        second = StepState(first.after)
        run_layer(encoder, mfcc, second)
    return {key: torch.zeros_like(value) if second.after[key].shape == value.shape else value[..., :0]
            for key, value in first.after.items()}  # fmt: skip


def _numpy(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)


def load_engine(folder: Path) -> EngineInfo:
    """The :class:`EngineInfo` of an engine folder, its graph files checked present."""
    folder = Path(folder)
    if not (folder / ENGINE_FILE).is_file():
        raise EngineError(f"{folder}: no {ENGINE_FILE}: not an engine folder of `vapmodel export --format onnx`")
    try:
        info = EngineInfo.read(folder / ENGINE_FILE)
    except InputError as error:
        raise EngineError(str(error)) from None
    missing = [part.file for part in info.parts if not (folder / part.file).is_file()]
    if missing:
        raise EngineError(f"{folder}: missing {', '.join(missing)}; export the engine again")
    return info


def check_engine_matches(folder: Path, info: EngineInfo, model: torch.nn.Module) -> None:
    """Refuse an engine exported from other weights than the run's (one line naming the folder)."""
    if info.backbone != type(model.backbone).__name__:
        raise EngineError(f"{folder}: engine of a {info.backbone} backbone, the run has {type(model.backbone).__name__}")
    if model_sha256(model) != info.model_sha256:
        which = "its frontend too" if model_sha256(model, info.frontend) != info.frontend_sha256 else "the frontend is the same"
        raise EngineError(f"{folder}: exported from other weights than this run's (sha256 differs; {which}): "
                          f"export it again from this run with `vapmodel export`")  # fmt: skip


def open_frontend(folder: Path, parts: Sequence[PartInfo], backbone: torch.nn.Module, threads: int = 1,
                  providers: Sequence[str] | None = None) -> OnnxFrontend:
    """The :class:`OnnxFrontend` of an engine folder's graphs, for a stream of ``backbone``."""
    files = {part.name: Path(folder) / part.file for part in parts}
    frontend = OnnxFrontend(ort_session(files["visual_stem"], threads, providers),
                            ort_session(files["visual_resnet"], threads, providers), stem_state_key(backbone))  # fmt: skip
    audio = next((part for part in parts if part.name == AUDIO_PART), None)
    if audio is not None:
        start = audio_encoder_state(backbone)
        if audio.inputs != ["mfcc", *start]:
            raise EngineError(f"{folder}: {audio.file} does not take this model's audio encoder state; "
                              "export the engine again")  # fmt: skip
        frontend.audio = ort_session(files[AUDIO_PART], threads, providers)
        frontend.audio_state = {key: tuple(value.shape[1:]) for key, value in start.items()}
    return frontend


def stem_state_key(backbone: torch.nn.Module) -> str:
    """The stream-state key of the frontend's one entry (the 3D stem's input tail)."""
    from vapmodel.frontend import empty_frontend_state

    (key,) = empty_frontend_state(backbone, 1)
    return key


def run_engine(folder: Path, model: torch.nn.Module, threads: int = 1,
               providers: Sequence[str] | None = None) -> OnnxFrontend:
    """The frontend of the engine in ``folder`` for a run's model (as loaded, before preparing it
    for streaming), refused with an :class:`EngineError` when it was exported from other weights."""
    info = load_engine(folder)
    check_engine_matches(folder, info, model)
    return open_frontend(folder, info.parts, model.backbone, threads, providers)
