"""MM-VAP model: shapes, causality, context limit, losses, fine-tuning modes, ablations."""

from __future__ import annotations

import pytest
import torch
from helpers import FrameConvBackbone
from torch import Tensor

from vapdata.constants import SAMPLES_PER_FRAME
from vapmodel.config import LossConfig, ModelConfig, load_config
from vapmodel.model import MMVAP, attention_bias, build_model, compute_losses, configure_finetuning
from vapmodel.objective import va_to_labels, vap_loss

T = 20  # frames at 25 Hz


def make_model(**overrides) -> MMVAP:
    torch.manual_seed(0)
    overrides.setdefault("finetune", "full")  # LoRA is tested with the real backbones
    settings = {"dim": 32, "layers": 2, "heads": 4, "dropout": 0.0, "context_limit_s": 0.4}
    config = ModelConfig(**(settings | overrides))
    backbone = FrameConvBackbone(causal=config.causal)
    return configure_finetuning(MMVAP(backbone, config, frame_hz=25)).eval()


def random_inputs(batch: int = 2, frames: int = T) -> tuple[Tensor, Tensor]:
    gen = torch.Generator().manual_seed(1)
    audio = torch.rand(batch, 2, frames * SAMPLES_PER_FRAME, generator=gen) * 2 - 1
    faces = torch.randint(0, 256, (batch, 2, frames, 112, 112), generator=gen, dtype=torch.uint8)
    return audio, faces


def test_output_shapes() -> None:
    model = make_model()
    out = model.predict(*random_inputs())
    assert out.vap_logits.shape == (2, T, 256)
    assert out.va_logits.shape == (2, T, 2)


@pytest.mark.parametrize("t", [0, 7, T - 2])
def test_causal_outputs_ignore_future_inputs(t: int) -> None:
    model = make_model()
    audio, faces = random_inputs()
    before = model.predict(audio, faces)
    audio2, faces2 = audio.clone(), faces.clone()
    audio2[..., (t + 1) * SAMPLES_PER_FRAME :] = torch.rand_like(audio2[..., (t + 1) * SAMPLES_PER_FRAME :])
    faces2[:, :, t + 1 :] = 255 - faces2[:, :, t + 1 :]
    after = model.predict(audio2, faces2)
    torch.testing.assert_close(after.vap_logits[:, : t + 1], before.vap_logits[:, : t + 1])
    torch.testing.assert_close(after.va_logits[:, : t + 1], before.va_logits[:, : t + 1])
    assert not torch.allclose(after.vap_logits[:, t + 1 :], before.vap_logits[:, t + 1 :])


def test_non_causal_setting_sees_the_future() -> None:
    model = make_model(causal=False)
    audio, faces = random_inputs()
    before = model.predict(audio, faces)
    faces2 = faces.clone()
    faces2[:, :, 10:] = 0
    after = model.predict(audio, faces2)
    assert not torch.allclose(after.vap_logits[:, 9], before.vap_logits[:, 9])


def test_causal_model_refuses_a_non_causal_backbone() -> None:
    with pytest.raises(ValueError, match="not causal"):
        MMVAP(FrameConvBackbone(causal=False), ModelConfig(causal=True))


def test_attention_bias_limits_context_in_frames() -> None:
    slopes = torch.tensor([0.5])
    bias = attention_bias(6, slopes, context_frames=3, causal=True)[0]
    allowed = torch.isfinite(bias)
    expected = torch.tensor([[0 <= i - j < 3 for j in range(6)] for i in range(6)])
    assert torch.equal(allowed, expected)
    assert bias[4, 2] == pytest.approx(-1.0)  # ALiBi: -slope * distance
    both_ways = torch.isfinite(attention_bias(6, slopes, 3, causal=False)[0])
    assert both_ways[1, 3] and not both_ways[0, 3]


def test_context_limit_bounds_what_attention_sees() -> None:
    model = make_model(context_limit_s=0.2)  # 5 frames, 2 layers, conv receptive field 3
    audio, faces = random_inputs()
    before = model.predict(audio, faces)
    faces2 = faces.clone()
    # frame 19 reaches back 2 layers · 2 attentions · 4 frames + 2 conv frames = frame 1
    faces2[:, :, :1] = 0
    after = model.predict(audio, faces2)
    torch.testing.assert_close(after.vap_logits[:, -1], before.vap_logits[:, -1])


def test_swapping_speakers_swaps_va_logits() -> None:
    model = make_model()
    audio, faces = random_inputs()
    out = model.predict(audio, faces)
    swapped = model.predict(audio.flip(1), faces.flip(1))
    torch.testing.assert_close(swapped.va_logits, out.va_logits.flip(-1))


def test_modality_ablations_blank_one_stream() -> None:
    audio, faces = random_inputs()
    audio_only = make_model(modality="audio")
    out = audio_only.predict(audio, faces)
    torch.testing.assert_close(audio_only.predict(audio, 255 - faces).vap_logits, out.vap_logits)
    assert not torch.allclose(audio_only.predict(audio * 0.5, faces).vap_logits, out.vap_logits)
    video_only = make_model(modality="video")
    out = video_only.predict(audio, faces)
    torch.testing.assert_close(video_only.predict(-audio * 0.3, faces).vap_logits, out.vap_logits)
    assert not torch.allclose(video_only.predict(audio, 255 - faces).vap_logits, out.vap_logits)


def test_loss_is_va_plus_vap_plus_mu_sem_and_masks_unlabelled_frames() -> None:
    model = make_model()
    out = model.predict(*random_inputs())
    codec = model.codec
    va = (torch.rand(2, T + codec.horizon_frames - 5, 2, generator=torch.Generator().manual_seed(3)) > 0.5).float()
    losses = compute_losses(out, va, codec, LossConfig(mu=0.2))
    expected = losses["va"] + losses["vap"] + 0.2 * losses["sem"]
    torch.testing.assert_close(losses["loss"], expected)
    # only the first T - 5 frames have a full label window: the rest do not count
    labels = va_to_labels(va, 25)
    assert labels.shape[1] == T - 5
    torch.testing.assert_close(losses["vap"], vap_loss(out.vap_logits[:, : T - 5], labels))
    no_sem = compute_losses(out, va, codec, LossConfig(semantic=False))
    assert "sem" not in no_sem
    torch.testing.assert_close(no_sem["loss"], no_sem["va"] + no_sem["vap"])


@pytest.mark.parametrize(("name", "finetune"), [("cpc_resnet", "frozen"), ("whisper_flamingo", "frozen"),
                                               ("cpc_resnet", "lora"), ("whisper_flamingo", "lora")])
def test_new_backbone_layers_train_in_frozen_and_lora_modes(name: str, finetune: str) -> None:
    """Only pretrained weights freeze: the layers a backbone adds train and get gradients."""
    config = load_config("tiny", [f"backbone.name={name}", f"model.finetune={finetune}"])
    torch.manual_seed(0)
    model = build_model(config).train()
    new = tuple(f"backbone.{m}." for m in model.backbone.new_modules)
    assert new
    for param_name, param in model.backbone.named_parameters(prefix="backbone"):
        adapter = "lora_" in param_name
        assert param.requires_grad == (param_name.startswith(new) or adapter), param_name
    audio, faces = random_inputs(batch=1, frames=10)
    va = torch.randint(0, 2, (1, 10 + model.codec.horizon_frames, 2)).float()
    compute_losses(model.predict(audio, faces), va, model.codec, LossConfig())["loss"].backward()
    grads = {n: p.grad for n, p in model.named_parameters() if n.startswith(new)}
    # every added layer is in the graph; the gradient may start at 0 behind Flamingo's zero-initialised gates
    assert all(g is not None for g in grads.values())
    assert sum(float(g.abs().sum()) for g in grads.values()) > 0


def test_heads_stay_trainable_and_get_gradients_in_frozen_mode() -> None:
    model = make_model(finetune="frozen").train()
    assert not model.backbone.new_modules  # the test backbone adds nothing: all of it is "pretrained"
    assert not any(p.requires_grad for p in model.backbone.parameters())
    va = torch.randint(0, 2, (2, T + model.codec.horizon_frames, 2)).float()
    compute_losses(model.predict(*random_inputs()), va, model.codec, LossConfig())["loss"].backward()
    for name, param in model.named_parameters():
        if not name.startswith("backbone."):
            assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_full_finetuning_trains_the_backbone() -> None:
    model = make_model(finetune="full")
    assert all(p.requires_grad for p in model.backbone.parameters())


@pytest.mark.parametrize("name", ["talknet", "whisper_flamingo", "cpc_resnet"])
def test_real_tiny_backbones_build_run_and_stay_causal(name: str) -> None:
    config = load_config("tiny", [f"backbone.name={name}", "model.finetune=frozen"])
    torch.manual_seed(0)
    model = build_model(config).eval()
    audio, faces = random_inputs(batch=1, frames=12)
    out = model.predict(audio, faces)
    assert out.vap_logits.shape == (1, 12, 256)
    faces2 = faces.clone()
    faces2[:, :, 8:] = 0
    audio2 = audio.clone()
    audio2[..., 8 * SAMPLES_PER_FRAME :] = 0
    after = model.predict(audio2, faces2)
    torch.testing.assert_close(after.vap_logits[:, :8], out.vap_logits[:, :8])


def test_lora_trains_adapters_and_every_added_layer() -> None:
    config = load_config("tiny", ["model.finetune=lora"])
    torch.manual_seed(0)
    model = build_model(config).train()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert any("lora_" in n for n in trainable)
    assert not any(n.startswith("backbone.") and "lora_" not in n for n in trainable)
    with_weights = {name for name in model.head_modules() if any(True for _ in getattr(model, name).parameters())}
    assert {n.split(".")[0] for n in trainable} >= with_weights
    audio, faces = random_inputs(batch=1, frames=10)
    va = torch.randint(0, 2, (1, 10 + model.codec.horizon_frames, 2)).float()
    compute_losses(model.predict(audio, faces), va, model.codec, LossConfig())["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing


@pytest.mark.parametrize("name", ["talknet", "whisper_flamingo", "cpc_resnet"])
def test_bounded_context_makes_frames_independent_of_where_the_window_starts(name: str) -> None:
    """With a 0.2 s context limit every tiny model looks back < 60 frames: a frame that far
    into a window gets the output it gets in the whole session (and a stream)."""

    config = load_config("tiny", [f"backbone.name={name}", "model.finetune=frozen", "model.context_limit_s=0.2"])
    torch.manual_seed(0)
    model = build_model(config).eval()
    audio, faces = random_inputs(batch=1, frames=120)
    start = 30
    with torch.no_grad():
        whole = model.predict(audio, faces).vap_logits[0]
        window = model.predict(audio[..., start * SAMPLES_PER_FRAME :], faces[:, :, start:]).vap_logits[0]
    torch.testing.assert_close(window[60:], whole[start + 60 :], atol=1e-5, rtol=0)
    assert (window[:5] - whole[start : start + 5]).abs().max() > 1e-4  # near its start a window differs
