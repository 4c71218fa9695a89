"""Live MM-VAP: one 40 ms frame in, that frame's predictions out, each frame computed once.

:class:`StreamingPredictor` runs a causal :class:`~vapmodel.model.MMVAP` incrementally
through its pure step function, ``model.step(inputs, state) -> (outputs, state)``: the
stream's state is a plain ``dict[str, Tensor]`` the predictor holds (``sp.state``) and
passes in, in which every temporal convolution keeps its last inputs, every windowed
statistic its last values, every attention the keys and values of the last
``context_frames − 1`` frames, the MFCC / log-mel framing its last samples (see
:mod:`vapmodel.backbones.streaming`). Nothing of a past frame is recomputed, and the
memory a stream holds stops growing once it has run for the context limit. Frame t of a
stream gets the output that :meth:`MMVAP.predict` gives frame t of the whole session in
one pass (to float rounding). Non-finite audio samples are replaced by silence, with one
warning per stream (:func:`repair_nonfinite`), so a bad frame never poisons the state.

Usage::

    sp = StreamingPredictor.from_run("runs/talknet")
    for audio, faces in source:        # (2, 640) float32 in [-1, 1]; (2, 112, 112) uint8 or None
        out = sp.step(audio, faces)    # out.p_now, out.p_future, out.va: (2,) numpy
    # or from two cameras: out = sp.step_frames(audio, (frame_a, frame_b)), a live causal face
    # tracker per speaker with the detector and crop preset of the run's build.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from vapdata.build.config import BuildConfig
from vapdata.constants import BUILD_CONFIG_NAME, CROP_SIZE, NO_FACE_GREY, SAMPLES_PER_FRAME
from vapdata.errors import InputError
from vapdata.faces import LiveFaceTracker
from vapdata.media.audio import repair_nonfinite
from vapmodel.backbones.speed import fold_batchnorms
from vapmodel.backbones.streaming import State, name_state_layers, state_nbytes
from vapmodel.frontend import FrontendStep
from vapmodel.lora import merge_lora
from vapmodel.model import MMVAP
from vapmodel.objective import p_now_p_future
from vapmodel.runs import load_run, run_build_config

__all__ = ["StepOutput", "StreamingError", "StreamingPredictor", "load_predictor", "prepare_model",
           "repair_nonfinite"]

N_SPEAKERS = 2
_PREPARED = "_prepared_for_streaming"  # set on the copies prepare_model makes


class StreamingError(InputError, ValueError):
    """A model that cannot run incrementally, or a frame of the wrong shape; the message says why."""


@dataclass(frozen=True)
class StepOutput:
    """Predictions for one frame (index ``frame``, 0-based) of a stream; arrays are (2,) per speaker."""

    frame: int
    p_now: np.ndarray  # P(speaker holds the floor in the next 0.6 s)
    p_future: np.ndarray  # ... in 0.6–2 s
    va: np.ndarray  # voice-activity probability of this frame
    mask: np.ndarray  # bool: the face was present (the crop was used, not mid-grey)
    boxes: np.ndarray | None = None  # step_frames: (2, 4) crop squares x0, y0, x1, y1 (NaN: no face)


def prepare_model(model: MMVAP) -> MMVAP:
    """An inference copy of ``model`` to stream: checked causal and incremental, in eval
    mode, LoRA merged, BatchNorms folded; share it between streams (preparing it again
    returns it as it is).

    The copy's LoRA adapters are folded into its weights (peft's attention wrappers merge
    and unmerge around every call, which a stream that caches projected keys cannot use),
    and so are the backbone's BatchNorms into the convolutions before them (the same
    outputs up to float rounding, one pass less over each feature map). ``model`` itself
    is left as it is.
    """
    if getattr(model, _PREPARED, False):
        return model
    if not model.causal:
        raise StreamingError(
            "the model is not causal (model.causal: false): it looks ahead, so it cannot run live; "
            "train it with model.causal: true"
        )
    if not model.backbone.streams:
        raise StreamingError(
            f"backbone {type(model.backbone).__name__} has no incremental form; stream a TalkNet, "
            "Whisper-Flamingo or CPC-ResNet model"
        )
    model = merge_lora(copy.deepcopy(model).eval())
    fold_batchnorms(model.backbone, model.backbone.conv_batchnorm_pairs())
    name_state_layers(model)  # the merged layers keep their names: the state's keys
    setattr(model, _PREPARED, True)
    return model


class StreamingPredictor:
    """Incremental MM-VAP over one stream; create one per stream, sharing the model.

    ``build_config``: the shards' build settings (``build_config.json``'s ``config``), whose
    face detector and crop preset :meth:`step_frames` tracks faces with; without it only
    :meth:`step` works.
    ``frontend``: a replacement of the backbone's per-frame frontend (an exported engine;
    see :meth:`MMVAP.step`). The stream's state is :attr:`state`, a ``dict[str, Tensor]``
    that each step replaces by the one the model's step function returns.
    """

    def __init__(self, model: MMVAP, build_config: BuildConfig | None = None,
                 frontend: FrontendStep | None = None) -> None:
        self.model = prepare_model(model)
        self.build_config = build_config
        self.frontend = frontend
        self.state: State = {}
        self.repaired_samples = 0  # non-finite audio samples replaced by 0 in this stream
        self._frame = 0
        self._trackers: list[LiveFaceTracker] | None = None
        parameter = next(self.model.parameters())
        self._device, self._dtype = parameter.device, parameter.dtype

    @classmethod
    def from_run(cls, run_dir: str | Path, weights: str = "best", build_config: BuildConfig | None = None,
                 engine: str | Path | None = None, providers: list[str] | None = None) -> StreamingPredictor:
        """The predictor of a trained run directory (``best`` or ``last`` weights).

        The face tracker's settings come from ``build_config``, else from a
        ``build_config.json`` in the run directory, else from the one of the shards it was
        trained on (run.json's ``shards``), when that is still there. ``engine``: an engine
        folder of this run (`vapmodel export --format onnx`) whose graphs compute the
        frontend through ONNX Runtime (``providers``, default the CPU; as many threads as
        torch has); one exported from other weights is refused (:class:`~vapmodel.engine.EngineError`).
        """
        run_dir = Path(run_dir)
        model, _, info = load_run(run_dir, weights)
        if build_config is None:
            build_config = run_build_config(run_dir, info)
        frontend = None
        if engine is not None:
            from vapmodel.engine import run_engine

            frontend = run_engine(Path(engine), model, torch.get_num_threads(), providers)
        return cls(model, build_config, frontend)

    def new_stream(self) -> StreamingPredictor:
        """A predictor for another stream: the same (prepared) model, frontend and tracker settings, fresh state."""
        return StreamingPredictor(self.model, self.build_config, self.frontend)

    @property
    def frame_hz(self) -> int:
        return self.model.frame_hz

    @property
    def context_frames(self) -> int:
        return self.model.context_frames

    @property
    def frame(self) -> int:
        """Index of the next frame :meth:`step` will take (frames seen so far)."""
        return self._frame

    def state_bytes(self) -> int:
        """Memory the stream's buffers hold (flat once the stream is past the context limit)."""
        return state_nbytes(self.state)

    def reset(self) -> None:
        """Forget the stream (and the face tracks): the next step is frame 0 again."""
        self.state = {}
        self.repaired_samples = 0
        self._frame = 0
        for tracker in self._trackers or ():
            tracker.reset()

    def step_frames(self, audio: np.ndarray | Tensor, frames) -> StepOutput:
        """:meth:`step` from the two speakers' raw camera frames instead of face crops.

        ``frames``: one per speaker, BGR (H, W, 3) or gray (H, W) uint8, or None for a speaker
        without a camera (no face). A causal face tracker per speaker (the build's detector
        and crop preset) cuts the crops; the output carries their ``boxes``.
        """
        if len(frames) != N_SPEAKERS:
            raise StreamingError(f"step_frames takes {N_SPEAKERS} camera frames (one per speaker), got {len(frames)}")
        crops = np.full((N_SPEAKERS, CROP_SIZE, CROP_SIZE), NO_FACE_GREY, np.uint8)
        present = np.zeros(N_SPEAKERS, bool)
        boxes = np.full((N_SPEAKERS, 4), np.nan, np.float32)
        for speaker, (tracker, frame) in enumerate(zip(self._face_trackers(), frames)):
            if frame is not None:
                crops[speaker], present[speaker], boxes[speaker] = tracker.update(frame)
        out = self.step(audio, crops, present)
        return StepOutput(out.frame, out.p_now, out.p_future, out.va, out.mask, boxes)

    def _face_trackers(self) -> list[LiveFaceTracker]:
        if self._trackers is None:
            if self.build_config is None:
                raise StreamingError(
                    "no build config for the face tracker: pass build_config (the shards' "
                    f"{BUILD_CONFIG_NAME}) or copy that file into the run directory"
                )
            self._trackers = [LiveFaceTracker.from_build_config(self.build_config) for _ in range(N_SPEAKERS)]
        return self._trackers

    def step(self, audio: np.ndarray | Tensor, faces: np.ndarray | Tensor | None = None,
             mask: np.ndarray | Tensor | None = None) -> StepOutput:
        """Predictions for the next frame from its audio (2, 640) float in [-1, 1] and its
        face crops (2, 112, 112) uint8 (None: no face); ``mask`` (2,) bool says which faces
        are present (default: all, when faces are given); absent ones are fed mid-grey."""
        audio_t = self._audio(audio, 1)
        faces_t, present = self._faces(None if faces is None else torch.as_tensor(faces)[:, None], mask, 1)
        out = self._run(audio_t, faces_t, present)
        return StepOutput(out.frame, out.p_now[0], out.p_future[0], out.va[0], out.mask[0])

    def steps(self, audio: np.ndarray | Tensor, faces: np.ndarray | Tensor | None = None,
              mask: np.ndarray | Tensor | None = None) -> StepOutput:
        """:meth:`step` for the next n frames at once: audio (2, 640·n), faces (2, n, 112, 112)
        or None, mask (2, n) or None; the outputs' arrays are (n, 2), ``frame`` the first one's
        index. The same incremental computation with less per-call overhead (files, benchmarks)."""
        n_frames = torch.as_tensor(audio).shape[-1] // SAMPLES_PER_FRAME
        audio_t = self._audio(audio, n_frames)
        faces_t, present = self._faces(faces, mask, n_frames)
        return self._run(audio_t, faces_t, present)

    def _run(self, audio: Tensor, faces: Tensor, present: np.ndarray) -> StepOutput:
        with torch.inference_mode():
            out, self.state = self.model.step(audio[None], faces[None], self.state, self.frontend)
        p_now, p_future = p_now_p_future(out.vap_logits[0].float().softmax(-1))
        va = out.va_logits[0].float().sigmoid()
        step = StepOutput(self._frame, p_now.cpu().numpy(), p_future.cpu().numpy(), va.cpu().numpy(), present.T)
        self._frame += audio.shape[-1] // SAMPLES_PER_FRAME
        return step

    def _audio(self, audio: np.ndarray | Tensor, n_frames: int) -> Tensor:
        audio_t = torch.as_tensor(audio, dtype=torch.float32)
        expected = (N_SPEAKERS, SAMPLES_PER_FRAME * n_frames)
        if audio_t.shape != expected or n_frames < 1:
            raise StreamingError(f"audio must be {expected} float32 ({SAMPLES_PER_FRAME} samples per frame "
                                 f"and speaker), got {tuple(audio_t.shape)}")
        clean, n_bad = repair_nonfinite(audio_t.numpy(force=True))
        if n_bad:
            audio_t = torch.from_numpy(clean)
            self._note_repair(n_bad, n_frames)
        return audio_t.to(self._device, self._dtype)

    def _note_repair(self, n_bad: int, n_frames: int) -> None:
        """Count repaired samples; warn on the first repair of the stream (later ones are counted only)."""
        if not self.repaired_samples:
            frames = f"frame {self._frame}" if n_frames == 1 else f"frames {self._frame}–{self._frame + n_frames - 1}"
            warnings.warn(
                f"stream {frames}: {n_bad} non-finite audio sample(s) (NaN or inf) replaced by 0 (silence); "
                "later repairs in this stream are counted in repaired_samples without a warning",
                RuntimeWarning, stacklevel=4,
            )
        self.repaired_samples += n_bad

    def _faces(self, faces: np.ndarray | Tensor | None, mask: np.ndarray | Tensor | None,
               n_frames: int) -> tuple[Tensor, np.ndarray]:
        """Faces (2, n, 112, 112) with absent ones mid-grey, and the face-present flags (2, n)."""
        shape = (N_SPEAKERS, n_frames, CROP_SIZE, CROP_SIZE)
        if mask is None:
            present = np.full((N_SPEAKERS, n_frames), faces is not None)
        else:
            present = np.array(mask.cpu().numpy() if isinstance(mask, Tensor) else mask, dtype=bool).reshape(N_SPEAKERS, -1)
            if present.shape != (N_SPEAKERS, n_frames):
                raise StreamingError(f"mask must be {(N_SPEAKERS, n_frames)[:1 if n_frames == 1 else 2]} bool, "
                                     f"got {np.shape(mask)}")
        if faces is None:
            present[:] = False
            return torch.full(shape, NO_FACE_GREY, dtype=torch.uint8, device=self._device), present
        faces_t = torch.as_tensor(faces)
        if faces_t.shape != shape or faces_t.dtype != torch.uint8:
            raise StreamingError(f"faces must be {shape[:1] + shape[2:] if n_frames == 1 else shape} uint8, "
                                 f"got {tuple(faces_t.shape)} {faces_t.dtype}")
        absent = torch.from_numpy(~present)
        if absent.any():
            faces_t = faces_t.clone()
            faces_t[absent] = NO_FACE_GREY
        return faces_t.to(self._device), present


def load_predictor(run_dir: str | Path, weights: str = "best", threads: int = 1, engine: str | Path | None = None,
                   providers: list[str] | None = None) -> StreamingPredictor:
    """The streaming predictor of a trained run, stepping on ``threads`` torch (and ONNX Runtime)
    CPU threads, its frontend through the ``engine`` folder if one is given.

    Raises :class:`~vapmodel.runs.RunError` (no such run or weights), :class:`StreamingError`
    (a run that cannot stream) or :class:`~vapmodel.engine.EngineError` (an engine of other
    weights); callers word them for their users.
    """
    torch.set_num_threads(threads)
    return StreamingPredictor.from_run(run_dir, weights=weights, engine=engine, providers=providers)


