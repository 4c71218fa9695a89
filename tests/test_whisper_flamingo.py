"""Whisper-Flamingo backbone: tiny forward/backward, gated fusion, causality, checkpoint
loading (Whisper-Flamingo Lightning, openai + fairseq), LoRA, real sizes."""

from __future__ import annotations

import argparse

import pytest
import torch

from vapdata.faces.crop import DEFAULT_CROP, mouth_roi
from vapmodel.backbones import build_backbone
from vapmodel.backbones.avhubert import AVHUBERT_SIZES, AVHubertVisualEncoder
from vapmodel.backbones.checkpoints import CheckpointError
from vapmodel.backbones.whisper import WHISPER_SIZES, WhisperEncoder
from vapmodel.backbones.whisper_flamingo import (
    WhisperFlamingo,
    WhisperFlamingoConfig,
    build_whisper_flamingo,
)
from vapmodel.lora import apply_lora, merge_lora

FRAMES = 10  # 0.4 s


def tiny(causal: bool = True, seed: int = 0, open_gates: bool = True) -> WhisperFlamingo:
    torch.manual_seed(seed)
    model = WhisperFlamingo(WhisperFlamingoConfig.tiny(causal)).eval()
    if open_gates:  # trained-looking gates so that the fusion matters
        with torch.no_grad():
            for block in model.fusion:
                block.attn_gate.fill_(0.8)
                block.ff_gate.fill_(-0.5)
    return model


def inputs(seed: int = 1, batch: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    audio = torch.randn(batch, 640 * FRAMES, generator=generator) * 0.1
    faces = torch.randint(0, 256, (batch, FRAMES, 112, 112), generator=generator).float()
    return audio, faces


def test_tiny_forward_and_backward():
    model = tiny(open_gates=False).train()
    audio, faces = inputs()
    out = model(audio, faces)
    assert out.shape == (2, FRAMES, model.dim)
    out.square().mean().backward()
    block = model.fusion[0]
    assert block.attn_gate.grad.abs().item() > 0 and block.ff_gate.grad.abs().item() > 0
    assert model.out_proj.weight.grad.abs().sum() > 0
    assert model.audio.blocks[0].attn.query.weight.grad.abs().sum() > 0


def test_gates_start_closed_so_video_enters_only_through_them():
    model = tiny(open_gates=False)
    audio, faces = inputs()
    other_faces = torch.flip(faces, dims=[1])
    with torch.no_grad():
        torch.testing.assert_close(model(audio, faces), model(audio, other_faces), rtol=0, atol=0)
        for block in model.fusion:
            block.attn_gate.fill_(0.5)
        assert not torch.allclose(model(audio, faces), model(audio, other_faces))


def test_features_have_the_documented_shapes():
    model = tiny()
    audio, faces = inputs()
    features = model.features(audio, faces)
    assert features["mel"].shape == (2, 80, 4 * FRAMES)
    assert features["mouths"].shape == (2, FRAMES, 88, 88)
    with pytest.raises(ValueError, match="640 per frame"):
        model.features(audio[:, :-1], faces)


@pytest.mark.parametrize("cut", [3, 7])
def test_causal_backbone_ignores_future_audio_and_faces(cut):
    model = tiny(causal=True)
    audio, faces = inputs()
    later_audio, later_faces = audio.clone(), faces.clone()
    later_audio[:, 640 * cut :] = torch.randn_like(later_audio[:, 640 * cut :])  # louder, too
    later_faces[:, cut:] = 255 - later_faces[:, cut:]
    with torch.no_grad():
        first, second = model(audio, faces), model(later_audio, later_faces)
    torch.testing.assert_close(first[:, :cut], second[:, :cut], atol=1e-5, rtol=0)
    assert not torch.allclose(first[:, cut:], second[:, cut:])


def test_non_causal_backbone_sees_the_future():
    model = tiny(causal=False)
    audio, faces = inputs()
    later_faces = faces.clone()
    later_faces[:, 5:] = 255 - later_faces[:, 5:]
    with torch.no_grad():
        assert not torch.allclose(model(audio, faces)[:, :5], model(audio, later_faces)[:, :5])


def test_batch_samples_do_not_leak_into_each_other():
    model = tiny()
    audio, faces = inputs(batch=2)
    with torch.no_grad():
        both = model(audio, faces)
        alone = model(audio[1:], faces[1:])
    torch.testing.assert_close(both[1:], alone, atol=1e-5, rtol=0)


def flamingo_lightning_state(
    source: WhisperFlamingo, decoder_blocks: int
) -> dict[str, torch.Tensor]:
    """A Whisper-Flamingo Lightning ``state_dict`` built from ``source``'s weights."""
    state = {f"model.encoder.{k}": v for k, v in source.audio.state_dict().items()}
    video = source.video.state_dict()
    video["feature_extractor_audio.proj.weight"] = torch.randn(source.config.avhubert.width, 104)
    video["mask_emb"] = torch.randn(104)
    state.update({f"model.encoder.video_model.w2v_model.{k}": v for k, v in video.items()})
    state["model.encoder.video_projection.weight"] = source.video_projection.proj.weight
    state["model.encoder.video_projection.bias"] = source.video_projection.proj.bias
    state["model.encoder.video_projection_scalar"] = source.video_projection.scalar
    width = source.config.whisper.width
    for index in range(decoder_blocks):
        prefix = f"model.decoder.blocks.{index}."
        block = source.fusion[index] if index < len(source.fusion) else source.fusion[0]
        state.update({prefix + k: v for k, v in block.state_dict().items()})
        state[prefix + "attn.query.weight"] = torch.randn(width, width)
        state[prefix + "cross_attn.key.weight"] = torch.randn(width, width)
        state[prefix + "mlp.0.weight"] = torch.randn(4 * width, width)
    state["model.decoder.token_embedding.weight"] = torch.randn(50, width)
    return {k: v.detach().clone() for k, v in state.items()}


def save_flamingo_checkpoint(path, source: WhisperFlamingo, decoder_blocks: int = 2) -> None:
    torch.save(
        {
            "state_dict": flamingo_lightning_state(source, decoder_blocks),
            "hyper_parameters": {"cfg": argparse.Namespace(lr=1e-4, model_name="tiny")},
            "epoch": 7,
        },
        path,
    )


def source_with_two_fusion_blocks() -> WhisperFlamingo:
    torch.manual_seed(5)
    config = WhisperFlamingoConfig.tiny()
    source = WhisperFlamingo(
        WhisperFlamingoConfig(
            whisper=config.whisper, avhubert=config.avhubert, fusion_layers=2, dim=config.dim
        )
    ).eval()
    with torch.no_grad():
        for index, block in enumerate(source.fusion):
            block.attn_gate.fill_(0.3 + index)
            block.ff_gate.fill_(-0.4)
        source.video_projection.scalar.fill_(0.7)
    return source


def test_whisper_flamingo_checkpoint_loads_every_part(tmp_path):
    source = source_with_two_fusion_blocks()
    path = tmp_path / "whisper-flamingo_en_small.ckpt"
    save_flamingo_checkpoint(path, source)
    model = WhisperFlamingo.from_pretrained(flamingo=path, fusion_layers=2, dim=source.dim).eval()
    assert model.config.whisper == source.config.whisper
    assert model.config.avhubert == source.config.avhubert
    model.out_proj.load_state_dict(source.out_proj.state_dict())  # the only new layer
    audio, faces = inputs()
    with torch.no_grad():
        torch.testing.assert_close(model(audio, faces), source(audio, faces), atol=1e-4, rtol=0)


def test_missing_gated_blocks_are_reported(tmp_path):
    source = source_with_two_fusion_blocks()
    path = tmp_path / "flamingo.ckpt"
    save_flamingo_checkpoint(path, source, decoder_blocks=2)
    with pytest.raises(CheckpointError, match=r"fusion\.2\.gated_x_attn\.query\.weight"):
        WhisperFlamingo.from_pretrained(flamingo=path, fusion_layers=3)


def test_separate_openai_and_fairseq_checkpoints(tmp_path):
    source = tiny()
    dims = source.config.whisper
    whisper_path = tmp_path / "whisper.pt"
    torch.save(
        {
            "dims": {
                "n_mels": dims.n_mels,
                "n_audio_ctx": dims.n_ctx,
                "n_audio_state": dims.width,
                "n_audio_head": dims.heads,
                "n_audio_layer": dims.layers,
            },
            "model_state_dict": {f"encoder.{k}": v for k, v in source.audio.state_dict().items()},
        },
        whisper_path,
    )
    avhubert_path = tmp_path / "avhubert.pt"
    torch.save({"model": source.video.state_dict(), "cfg": argparse.Namespace(x=1)}, avhubert_path)
    model = build_backbone(
        "whisper_flamingo",
        size="base",
        causal=True,
        dim=source.dim,
        fusion_layers=1,
        whisper_checkpoint=str(whisper_path),
        avhubert_checkpoint=str(avhubert_path),
    ).eval()
    assert all(block.attn_gate.item() == 0 for block in model.fusion)  # no fusion weights given
    mel = torch.randn(1, 80, 4 * FRAMES)
    mouths = torch.randn(1, FRAMES, 88, 88)
    with torch.no_grad():
        torch.testing.assert_close(model.audio(mel), source.audio(mel), atol=1e-5, rtol=0)
        torch.testing.assert_close(model.video(mouths), source.video(mouths), atol=1e-5, rtol=0)


def test_lora_targets_whisper_and_avhubert_attention_and_changes_the_output():
    model = tiny()
    audio, faces = inputs()
    with torch.no_grad():
        before = model(audio, faces)
    apply_lora(model, report=False)
    adapted = {
        name.rsplit(".lora_A", 1)[0] for name, _ in model.named_parameters() if ".lora_A." in name
    }
    config = model.config
    assert len(adapted) == 4 * config.whisper.layers + 4 * config.avhubert.layers
    assert all(name.startswith(("audio.blocks.", "video.encoder.layers.")) for name in adapted)
    lora_a = model.audio.blocks[0].attn.query.lora_A["default"]
    assert (
        lora_a.weight.shape[0] == 32 and model.audio.blocks[0].attn.query.scaling["default"] == 2.0
    )
    with torch.no_grad():
        torch.testing.assert_close(model(audio, faces), before, rtol=0, atol=0)  # B starts at 0
        for name, parameter in model.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0, 0.05)
        assert not torch.allclose(model(audio, faces), before, atol=1e-4)
    frozen = [
        n
        for n, p in model.named_parameters()
        if n.startswith(("audio.", "video.")) and "lora_" not in n
    ]
    assert frozen and not any(model.get_parameter(n).requires_grad for n in frozen)


def test_lora_step_trains_adapters_and_new_layers_only_and_merges():
    model = apply_lora(tiny(), report=False)
    for name in WhisperFlamingo.new_modules:
        assert all(p.requires_grad for p in getattr(model, name).parameters()), name
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0, 0.05)
    trainable = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    optimiser = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    audio, faces = inputs()
    model(audio, faces).square().mean().backward()
    optimiser.step()
    params = dict(model.named_parameters())
    changed = [n for n, before in trainable.items() if not torch.equal(params[n], before)]
    assert set(changed) == set(trainable), set(trainable) - set(changed)
    assert all(torch.equal(params[n], before) for n, before in frozen.items())
    model.eval()
    with torch.no_grad():
        adapted = model(audio, faces)
        merge_lora(model)
        assert not any("lora_" in n for n, _ in model.named_parameters())
        torch.testing.assert_close(model(audio, faces), adapted, atol=1e-4, rtol=0)


def test_real_size_is_built_from_its_parts():
    """Whisper small + AV-HuBERT Large, built on the meta device (no memory, never trained)."""
    with torch.device("meta"):
        model = WhisperFlamingo(WhisperFlamingoConfig())
        audio = WhisperEncoder(WHISPER_SIZES["small"])
        video = AVHubertVisualEncoder(AVHUBERT_SIZES["large"])

    def count(module):
        return sum(p.numel() for p in module.parameters())

    width = 768
    gated_block = 12 * width**2 + 12 * width + 2  # attention, 2 LNs, 4x MLP, 2 gates
    expected = (
        count(audio)
        + count(video)
        + (1024 * width + width + 1)
        + 2 * gated_block
        + width * 256
        + 256
    )
    assert count(model) == expected


def test_mouth_region_follows_the_crop_preset_of_the_shards():
    assert build_whisper_flamingo(size="tiny").config.mouth_roi == mouth_roi(DEFAULT_CROP)
    assert build_whisper_flamingo(size="tiny", crop="head").config.mouth_roi == mouth_roi("head")
