"""Evaluation that computes each frame once: equal to window recompute and to one whole-session pass."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import OVERRIDES, SMALL_LAYOUT, FrameConvBackbone, chunk_of, session_arrays

from vapmodel.config import ModelConfig, load_config
from vapmodel.evaluate import WindowPlan, predict_session
from vapmodel.inference import predict_session_once
from vapmodel.model import MMVAP, build_model
from vapmodel.objective import p_now_p_future


def noisy_session(n_frames: int, seed: int = 1) -> dict[str, np.ndarray]:
    arrays = session_arrays(n_frames, seed)
    rng = np.random.default_rng(seed)
    arrays["audio"] = rng.uniform(-1, 1, arrays["audio"].shape).astype(np.float32)
    arrays["faces"] = rng.integers(0, 256, arrays["faces"].shape, dtype=np.uint8)
    return arrays


def test_once_per_chunk_equals_window_recompute_where_the_context_is_the_same() -> None:
    """A model that reaches 10 frames back gives every frame the same output from a 40-frame
    window (the window path sees ≥ 40 − 8 frames of past) and from its chunk."""
    torch.manual_seed(0)
    config = ModelConfig(dim=16, layers=1, heads=2, dropout=0.0, context_limit_s=0.32, finetune="full")
    model = MMVAP(FrameConvBackbone(), config).eval()
    arrays = session_arrays(25 * 21, 1)
    arrays["audio"] = np.random.default_rng(1).uniform(-1, 1, arrays["audio"].shape).astype(np.float32)
    chunks = [chunk_of(arrays, span) for span in SMALL_LAYOUT.chunks(25 * 21)]
    assert len(chunks) >= 4
    windows = predict_session(model, chunks, WindowPlan(context=40, step=8), batch_size=4)
    once = predict_session_once(model, list(reversed(chunks)), context=40)
    np.testing.assert_allclose(once.p_now, windows.p_now, rtol=0, atol=1e-6)
    np.testing.assert_allclose(once.p_future, windows.p_future, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(once.va, windows.va)


@pytest.mark.parametrize("backbone", ["talknet", "whisper_flamingo"])
def test_once_per_chunk_equals_one_pass_over_the_whole_session(backbone: str) -> None:
    """The real tiny backbones under LoRA (their frontend run over each chunk in blocks)."""
    config = load_config("tiny", [*OVERRIDES, "model.finetune=lora", f"backbone.name={backbone}"])
    torch.manual_seed(0)
    model = build_model(config).eval()
    n_frames = 25 * 18
    arrays = noisy_session(n_frames)
    chunks = [chunk_of(arrays, span) for span in SMALL_LAYOUT.chunks(n_frames)]
    once = predict_session_once(model, chunks, context=50)
    with torch.no_grad():
        out = model.predict(torch.from_numpy(arrays["audio"])[None], torch.from_numpy(arrays["faces"])[None])
    p_now, p_future = (p[0].numpy() for p in p_now_p_future(out.vap_logits.softmax(-1)))
    np.testing.assert_allclose(once.p_now, p_now, rtol=0, atol=1e-5)
    np.testing.assert_allclose(once.p_future, p_future, rtol=0, atol=1e-5)
