"""The split between a backbone's pretrained per-frame frontend and the rest (the trunk).

A backbone that declares ``frontend_inputs`` (see :class:`~vapmodel.backbones.base.Backbone`)
computes ``encode(**f) == trunk(**rest, **frontend(**inputs))``. The frontend is causal
with a receptive field of ``frontend_lead_frames + 1`` frames, so its output at a frame
depends only on that frame and the few before it, never on where a window starts,
provided the frontend sees those past frames:

- raw training windows carry ``frontend_lead_frames`` frames of lead-in before the window
  (fewer at the start of a chunk, where the chunk itself starts with no past), used by the
  frontend only and dropped from its output;
- the feature cache (:mod:`vapmodel.cache`) stores the frontend output of every frame of
  a chunk, computed over the chunk; a window then reads its frames from there.

Both give every frame the same frontend output, so training from raw inputs and from
the cache compute the same losses.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vapdata.constants import CROP_SIZE
from vapmodel.backbones.base import Backbone
from vapmodel.data import audio_channels_first

LEAD_KEY = "frontend_lead"  # per-sample number of real lead-in frames (B,) or (B, 2)


def has_frontend(backbone: Backbone) -> bool:
    """Whether the backbone declares a separable per-frame frontend."""
    return bool(backbone.frontend_inputs)


def lead_frames(backbone: Backbone) -> int:
    """Frames of lead-in a raw window needs so its frontend output matches the cache's (0: none)."""
    return backbone.frontend_lead_frames if has_frontend(backbone) and backbone.causal else 0


def frontend_parameters(backbone: Backbone) -> list[nn.Parameter]:
    """Parameters of the frontend modules."""
    return [p for name in backbone.frontend_modules for p in backbone.get_submodule(name).parameters()]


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

    Each block is run with the ``frontend_lead_frames`` frames before it, whose outputs are
    dropped, so the result equals one pass over the whole sequence at bounded memory.
    """
    n_frames = next(iter(inputs.values())).shape[1]
    lead = backbone.frontend_lead_frames
    parts: list[dict[str, Tensor]] = []
    for start in range(0, n_frames, block_frames):
        first = max(0, start - lead)
        out = backbone.frontend(**{k: v[:, first : start + block_frames] for k, v in inputs.items()})
        parts.append({name: value[:, start - first :] for name, value in out.items()})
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


def encode(backbone: Backbone, features: dict[str, Tensor]) -> Tensor:
    """Backbone embeddings (B, T, dim) from raw features, raw features with lead-in, or cached
    frontend outputs (the features then hold the frontend's outputs instead of its inputs)."""
    if not has_frontend(backbone):
        return backbone.encode(**features)
    rest = dict(features)
    lead = rest.pop(LEAD_KEY, None)
    if not all(key in rest for key in backbone.frontend_inputs):
        return backbone.trunk(**rest)  # cached frontend outputs
    inputs = {key: rest.pop(key) for key in backbone.frontend_inputs}
    return backbone.trunk(**rest, **run_frontend(backbone, inputs, lead))


class WindowFeatures:
    """The loader-side features of a model's windows (run in the loader workers; no learnt weights).

    Raw windows: ``model.input_features`` of the window, with the frontend inputs of the
    lead-in frames put in front. Cached windows: the trunk's features of the window's audio
    plus the cached frontend outputs as float32.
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
        backbone = self.model.backbone
        silent = audio.new_zeros((*audio.shape[:2], audio.shape[2] // faces.shape[2] * lead_faces.shape[2]))
        before = self.model.input_features(silent, lead_faces)
        for key in backbone.frontend_inputs:
            features[key] = torch.cat([before[key], features[key]], dim=2)
        features[LEAD_KEY] = lead[:, None].expand(-1, audio.shape[1])
        return features

    def _cached(self, audio: Tensor, frontend: dict[str, Tensor]) -> dict[str, Tensor]:
        b, s, t = next(iter(frontend.values())).shape[:3]
        # the frontend inputs computed from these faces are dropped: no memory behind them
        placeholder = torch.zeros((), dtype=torch.uint8).expand(b, s, t, CROP_SIZE, CROP_SIZE)
        features = self.model.input_features(audio, placeholder)
        for key in self.model.backbone.frontend_inputs:
            features.pop(key)
        return {**features, **{name: value.float() for name, value in frontend.items()}}
