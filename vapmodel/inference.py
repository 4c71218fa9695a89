"""Session inference that computes each frame once: one bounded-context forward per chunk.

The window-recompute path (:func:`vapmodel.evaluate.predict_session`) predicts a frame
with a window of ``data.context_s`` that ends at it, so every frame passes the model
about ``context_s / step_s`` times (20 at 10 s / 0.5 s). Here each chunk of a session
runs through the model once, as one sequence: every attention and statistic of a causal
model is bounded by its context limit, so a frame's output depends only on its bounded
past, however long the sequence. Chunk ``k`` predicts the same frames as in the window
path (from ``start_k + context``, where it holds at least ``context`` frames of past, up
to where chunk ``k + 1`` takes over), so with the shards' 12 s chunk overlap each frame
is computed about 1.24 times. For a causal model whose receptive field fits in the
window path's context (``context − step`` frames) both paths give the same outputs; a
model that reaches further back sees more of its past here than in a window.

The frontend of a backbone with a split (:mod:`vapmodel.frontend`) runs over the chunk
in blocks, or is read from the feature cache (``data.feature_cache``), which holds the
same per-chunk values.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vapdata.index import IndexEntry
from vapdata.shards import iter_shard_chunks, session_shards
from vapmodel.cache import cached_sessions
from vapmodel.config import ConfigError
from vapmodel.data import audio_channels_first, decode_chunks
from vapmodel.frontend import (
    WindowFeatures,
    chunk_input_features,
    has_frontend,
    pop_frontend_frames,
)
from vapmodel.model import MMVAP
from vapmodel.objective import p_now_p_future


@dataclass
class SessionOutput:
    """Per-frame model output and VA of one whole session."""

    session: str
    language: str | None
    va: np.ndarray  # (N, 2) uint8
    p_now: np.ndarray  # (N, 2)
    p_future: np.ndarray  # (N, 2)


def chunk_targets(chunks: list[Any], context: int, lookahead: int = 0) -> list[tuple[int, int]]:
    """Session frames [first, end) each chunk predicts (see the module docstring).

    ``lookahead`` (non-causal windows, :mod:`vapmodel.evaluate`): a frame's window ends
    that many frames after it, so chunk ``k + 1`` takes over ``lookahead`` frames earlier
    (the last frames of a session see less).
    """
    firsts = [0] + [c.start_frame + context - lookahead for c in chunks[1:]]
    ends = firsts[1:] + [chunks[-1].start_frame + chunks[-1].n_frames]
    for chunk, end in zip(chunks[:-1], ends):
        if end + lookahead > chunk.start_frame + chunk.n_frames:
            raise ConfigError(
                f"{chunk.key}: chunks overlap by less than the {context}-frame context; "
                "rebuild the shards with a longer window or lower data.context_s"
            )
    return list(zip(firsts, ends))


def chunk_features(model: MMVAP, chunk: Any, device: torch.device) -> dict[str, torch.Tensor]:
    """Model features (1, 2, F, …) of a whole chunk, the frontend's outputs already computed
    (or taken from a cached chunk)."""
    cached = getattr(chunk, "frontend", None)
    if cached is not None:
        audio = torch.from_numpy(audio_channels_first(chunk.audio))[None].to(device)
        frontend = {name: torch.from_numpy(np.ascontiguousarray(v))[None].to(device) for name, v in cached.items()}
        return WindowFeatures(model)(audio, frontend=frontend)
    features = chunk_input_features(model, chunk, device)
    if not has_frontend(model.backbone):
        return features
    outputs = pop_frontend_frames(model.backbone, features)
    return {**features, **{name: value.unflatten(0, (1, 2)) for name, value in outputs.items()}}


def blank_output(chunks: list[Any]) -> SessionOutput:
    """The session's output arrays for its chunks (sorted by start frame): VA filled in,
    probabilities zero until a prediction writes them."""
    n_frames = chunks[-1].start_frame + chunks[-1].n_frames
    va = np.zeros((n_frames, 2), np.uint8)
    for chunk in chunks:
        va[chunk.start_frame : chunk.start_frame + chunk.n_frames] = chunk.va
    zeros = np.zeros((n_frames, 2), np.float32)
    return SessionOutput(chunks[0].meta.session, chunks[0].meta.language, va, zeros, zeros.copy())


@torch.no_grad()
def predict_session_once(model: MMVAP, chunks: Iterable[Any], context: int) -> SessionOutput:
    """Per-frame outputs of one session (chunks in any order), one forward per chunk."""
    chunks = sorted(chunks, key=lambda c: c.start_frame)
    output = blank_output(chunks)
    p_now, p_future = output.p_now, output.p_future
    device = next(model.parameters()).device
    for chunk, (first, end) in zip(chunks, chunk_targets(chunks, context)):
        offset = chunk.start_frame
        out = model(chunk_features(model, chunk, device))
        now, future = (p[0].cpu().numpy() for p in p_now_p_future(out.vap_logits.float().softmax(-1)))
        p_now[first:end] = now[first - offset : end - offset]
        p_future[first:end] = future[first - offset : end - offset]
    return output


def session_chunks(shards_dir: Path, entry: IndexEntry, cache: Any = None) -> Iterator[Any]:
    """Decoded chunks of one session: from its shards, or from the feature cache
    (``cache``: a (folder, info) pair from :func:`vapmodel.cache.check_cache`)."""
    if cache is None:
        yield from iter_shard_chunks(session_shards(shards_dir, [entry]))  # sample counts checked against the index
        return
    yield from decode_chunks(**cached_sessions(*cache, [entry]))


def predict_sessions(
    model: MMVAP, entries: list[IndexEntry], predict: Callable[[IndexEntry], SessionOutput], progress: bool = True
) -> Iterator[SessionOutput]:
    """``predict(entry)`` for every session in eval mode, with a progress bar (the model's mode restored after)."""
    was_training = model.training
    model.eval()
    try:
        for entry in tqdm(entries, desc="sessions", unit="session", disable=not progress):
            yield predict(entry)
    finally:
        model.train(was_training)


def predict_sessions_once(
    model: MMVAP, shards_dir: Path, entries: list[IndexEntry], context: int, cache: Any = None,
    progress: bool = True,
) -> Iterator[SessionOutput]:
    """:func:`predict_session_once` for every indexed session, with a progress bar."""
    return predict_sessions(
        model, entries, lambda entry: predict_session_once(model, session_chunks(shards_dir, entry, cache), context),
        progress,
    )
