"""The one seam between a backbone's pretrained per-frame frontend and its temporal trunk.

A backbone that declares ``frontend_inputs`` (see :class:`~vapmodel.backbones.base.Backbone`)
computes ``encode(**f) == trunk(**trunk_features, **frontend(**frontend_features))``:
``trunk_features`` from the audio (MFCC, log-mel), ``frontend_features`` from the faces
(the faces, mouth crops). The frontend is causal with a receptive field of
``frontend_lead_frames + 1`` frames, so its output at a frame depends only on that frame
and the few before it, never on where a window starts, provided the frontend sees those
past frames. Everything that runs a frontend goes through this module:

- a stream step (:meth:`vapmodel.model.MMVAP.step`) calls :func:`frontend_step`, a pure
  ``(inputs, state) -> (outputs, state)`` whose state is the 3D stem's fixed-shape input
  tail (:func:`empty_frontend_state`); an exported engine replaces exactly this function;
- the feature cache (:mod:`vapmodel.cache`) and whole-session inference run it over a chunk
  in blocks, each block continuing the state of the one before (:func:`frontend_frames`),
  and the trunk then reads the stored outputs (:meth:`vapmodel.model.MMVAP.trunk_input_features`
  computes the trunk's features only);
- raw training windows carry ``frontend_lead_frames`` frames of lead-in before the window
  (fewer at the start of a chunk, where the chunk itself starts with no past), used by the
  frontend only and dropped from its output (:func:`run_frontend`).

All give every frame the same frontend output, so training from raw inputs and from the
cache compute the same losses, and a stream the same outputs as a whole-session pass.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vapdata.constants import CROP_SIZE, NO_FACE_GREY
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.streaming import State, StepState
from vapmodel.data import audio_channels_first

LEAD_KEY = "frontend_lead"  # per-sample number of real lead-in frames (B,) or (B, 2)

# (frontend inputs, stream state) -> (frontend outputs, the frontend's new state entries); a step
# with a ``trunk_inputs`` attribute (names of trunk features) also gets those features and
# computes the first trunk layers on them (an engine's exported audio encoder, see vapmodel.engine)
FrontendStep = Callable[[dict[str, Tensor], Mapping[str, Tensor]], tuple[dict[str, Tensor], State]]


def has_frontend(backbone: Backbone) -> bool:
    """Whether the backbone declares a separable per-frame frontend."""
    return bool(backbone.frontend_inputs)


def lead_frames(backbone: Backbone) -> int:
    """Frames of lead-in a raw window needs so its frontend output matches the cache's (0: none)."""
    return backbone.frontend_lead_frames if has_frontend(backbone) and backbone.causal else 0


def frontend_parameters(backbone: Backbone) -> list[nn.Parameter]:
    """Parameters of the frontend modules."""
    return [p for name in backbone.frontend_modules for p in backbone.get_submodule(name).parameters()]


def frontend_step(backbone: Backbone, inputs: dict[str, Tensor],
                  state: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], State]:
    """The frontend over the next T frames of a stream: its outputs and its new state entries.

    ``inputs``: :meth:`~Backbone.frontend_features` of the faces (N, T, …), N = batch ·
    speakers; ``state``: the stream's state (only the frontend's entries are read; missing
    ones are the stream's start). Returns only the frontend's entries; ``state`` is left
    unchanged. The reference an exported frontend engine is held to.
    """
    carry = StepState(state)
    outputs = backbone.frontend(**inputs, state=carry)
    return outputs, carry.after


def empty_frontend_state(backbone: Backbone, n: int, device: torch.device | str | None = None) -> State:
    """The frontend's state at a stream's start as explicit zeros (the same as no entries),
    with the fixed shapes every later step has: the graph inputs of an exported frontend."""
    grey = torch.full((n, 1, CROP_SIZE, CROP_SIZE), float(NO_FACE_GREY), device=device)
    with torch.no_grad():
        _, entries = frontend_step(backbone, backbone.frontend_features(grey), {})
    return {key: torch.zeros_like(value) for key, value in entries.items()}


def run_frontend(backbone: Backbone, inputs: dict[str, Tensor], lead: Tensor | None) -> dict[str, Tensor]:
    """Frontend outputs for the window frames of ``inputs`` (time axis 1).

    ``lead`` None: the inputs are the window itself. Otherwise they start with
    ``frontend_lead_frames`` lead-in frames of which the last ``lead[i]`` are real for
    sample i (the rest is filler before a chunk start): each group of samples with the
    same lead runs from its first real frame, so filler never reaches the output.
    """
    if lead is None:
        return backbone.frontend(**inputs)
    width = backbone.frontend_lead_frames
    n_window = next(iter(inputs.values())).shape[1] - width
    outputs: dict[str, Tensor] = {}
    for value in torch.unique(lead).tolist():
        rows = (lead == value).nonzero().squeeze(1)
        part = backbone.frontend(**{k: v[rows, width - value :] for k, v in inputs.items()})
        for name, out in part.items():
            if name not in outputs:
                outputs[name] = out.new_empty((lead.shape[0], n_window, *out.shape[2:]))
            outputs[name][rows] = out[:, value:]
    return outputs


def frontend_frames(backbone: Backbone, inputs: dict[str, Tensor], block_frames: int = 250) -> dict[str, Tensor]:
    """Frontend outputs of a whole sequence (time axis 1), computed in blocks of frames.

    Each block continues the stream state of the one before (:func:`frontend_step`), so the
    result equals one pass over the whole sequence at bounded memory, each frame computed once.
    """
    n_frames = next(iter(inputs.values())).shape[1]
    state: State = {}
    parts: list[dict[str, Tensor]] = []
    for start in range(0, n_frames, block_frames):
        out, state = frontend_step(backbone, {k: v[:, start : start + block_frames] for k, v in inputs.items()}, state)
        parts.append(out)
    return {name: torch.cat([part[name] for part in parts], dim=1) for name in parts[0]}


def chunk_input_features(model: nn.Module, chunk: Any, device: torch.device | None = None) -> dict[str, Tensor]:
    """``model.input_features`` (1, 2, F, …) of a whole decoded chunk, on ``device``."""
    audio = torch.from_numpy(audio_channels_first(chunk.audio))[None].to(device)
    faces = torch.from_numpy(np.ascontiguousarray(chunk.faces))[None].to(device)
    return model.input_features(audio, faces)


def pop_frontend_frames(backbone: Backbone, features: dict[str, Tensor]) -> dict[str, Tensor]:
    """Frontend outputs (2, F, C) of a chunk's input features (:func:`frontend_frames`); the
    frontend inputs are removed from ``features``."""
    inputs = {key: features.pop(key).flatten(0, 1) for key in backbone.frontend_inputs}
    return frontend_frames(backbone, inputs)


def encode(backbone: Backbone, features: dict[str, Tensor], state: StepState | None = None,
           frontend: FrontendStep | None = None) -> Tensor:
    """Backbone embeddings (B, T, dim) from raw features, raw features with lead-in, or cached
    frontend outputs (the features then hold the frontend's outputs instead of its inputs).

    ``state``: a stream step's state (None offline); the frontend then runs through
    ``frontend`` (default :func:`frontend_step`), whose new entries join the step's state.
    """
    if not has_frontend(backbone):
        return backbone.encode(**features, state=state)
    rest = dict(features)
    lead = rest.pop(LEAD_KEY, None)
    if not all(key in rest for key in backbone.frontend_inputs):
        return backbone.trunk(**rest, state=state)  # cached frontend outputs
    inputs = {key: rest.pop(key) for key in backbone.frontend_inputs}
    if state is None:
        return backbone.trunk(**rest, **run_frontend(backbone, inputs, lead))
    run = frontend or partial(frontend_step, backbone)
    # an engine may run trunk layers too (TalkNet's audio encoder): it takes their features
    inputs.update({key: rest.pop(key) for key in getattr(run, "trunk_inputs", ())})
    outputs, entries = run(inputs, state.before)
    for key, value in entries.items():
        state.put(key, value)
    return backbone.trunk(**rest, **outputs, state=state)


class WindowFeatures:
    """The loader-side features of a model's windows (run in the loader workers; no learnt weights).

    Raw windows: ``model.input_features`` of the window, with the frontend inputs of the
    lead-in frames put in front (only those are computed for the lead-in). Cached windows:
    the trunk's features of the window's audio plus the cached frontend outputs as float32.
    """

    def __init__(self, model: nn.Module) -> None:
        self.model = model

    def __call__(
        self,
        audio: Tensor,
        faces: Tensor | None = None,
        lead_faces: Tensor | None = None,
        lead: Tensor | None = None,
        frontend: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        if frontend is not None:
            return self._cached(audio, frontend)
        features = self.model.input_features(audio, faces)
        if lead is None:
            return features
        before = self.model.frontend_input_features(lead_faces)
        for key, value in before.items():
            features[key] = torch.cat([value, features[key]], dim=2)
        features[LEAD_KEY] = lead[:, None].expand(-1, audio.shape[1])
        return features

    def _cached(self, audio: Tensor, frontend: dict[str, Tensor]) -> dict[str, Tensor]:
        features = self.model.trunk_input_features(audio)
        return {**features, **{name: value.float() for name, value in frontend.items()}}
