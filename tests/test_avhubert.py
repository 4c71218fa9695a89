"""AV-HuBERT visual encoder: fairseq checkpoints through the restricted unpickler,
equivalence with a literal re-implementation of fairseq's forward, causality, sizes."""

from __future__ import annotations

import argparse
import sys
import types

import pytest
import torch
import torch.nn.functional as F
from helpers import stream_calls

from vapdata.faces.crop import DEFAULT_CROP, mouth_roi
from vapmodel.backbones.avhubert import (
    AVHUBERT_SIZES,
    AVHubertDims,
    AVHubertVisualEncoder,
    load_avhubert,
    mouth_rois,
)
from vapmodel.backbones.checkpoints import CheckpointError, SkippedObject, load_checkpoint
from vapmodel.backbones.streaming import set_context_frames

DIMS = AVHubertDims(width=64, layers=2, heads=2, ffn=96, conv_pos=8, conv_pos_groups=4, resnet_channels=4)
FRAMES = 6


def randomised_state(dims: AVHubertDims, seed: int = 0) -> dict[str, torch.Tensor]:
    """Weights of our module with every tensor (norms, BN statistics, gains) made random."""
    torch.manual_seed(seed)
    state = AVHubertVisualEncoder(dims).state_dict()
    for key, value in state.items():
        if key.endswith("num_batches_tracked"):
            continue
        if key.endswith("running_var") or key.endswith("weight_g"):
            state[key] = value.uniform_(0.5, 1.5)
        elif value.dim() == 1:
            state[key] = value.normal_(0, 0.1) + (1.0 if key.endswith("weight") else 0.0)
        else:
            state[key] = value.normal_(0, 0.5 / value[0].numel() ** 0.5)
    return state


def fairseq_forward(state: dict[str, torch.Tensor], mouths: torch.Tensor, heads: int) -> torch.Tensor:
    """AV-HuBERT's video-only ``extract_finetune`` written out literally with functional ops
    on the fairseq state dict (ResEncoder, SubModel, concat with zero audio, LayerNorm,
    post_extract_proj, wav2vec2 TransformerEncoder with a weight-normed, SamePad'ed
    positional conv and fairseq's multi-head attention fast path)."""

    def bn(x, p):
        return F.batch_norm(x, state[p + ".running_mean"], state[p + ".running_var"],
                            state[p + ".weight"], state[p + ".bias"], training=False, eps=1e-5)

    def prelu(x, p):
        return F.prelu(x, state[p + ".weight"])

    r = "feature_extractor_video.resnet."
    x = mouths.unsqueeze(1)  # B, 1, T, H, W
    x = F.conv3d(x, state[r + "frontend3D.0.weight"], stride=(1, 2, 2), padding=(2, 3, 3))
    x = prelu(bn(x, r + "frontend3D.1"), r + "frontend3D.2")
    x = F.max_pool3d(x, (1, 3, 3), (1, 2, 2), (0, 1, 1))
    b, c, t, h, w = x.shape
    x = x.transpose(1, 2).reshape(b * t, c, h, w)
    for layer in range(1, 5):
        for block in range(2):
            p = f"{r}trunk.layer{layer}.{block}."
            stride = 2 if layer > 1 and block == 0 else 1
            out = F.conv2d(x, state[p + "conv1.weight"], stride=stride, padding=1)
            out = prelu(bn(out, p + "bn1"), p + "relu1")
            out = bn(F.conv2d(out, state[p + "conv2.weight"], padding=1), p + "bn2")
            residual = x
            if p + "downsample.0.weight" in state:
                residual = bn(F.conv2d(x, state[p + "downsample.0.weight"], stride=stride), p + "downsample.1")
            x = prelu(out + residual, p + "relu2")
    x = F.adaptive_avg_pool2d(x, 1).view(b, t, -1).transpose(1, 2)  # B, 512, T
    video = F.linear(x.transpose(1, 2), state["feature_extractor_video.proj.weight"],
                     state["feature_extractor_video.proj.bias"]).transpose(1, 2)  # B, D, T
    features = torch.cat([torch.zeros_like(video), video], dim=1).transpose(1, 2)
    d = video.shape[1]
    features = F.layer_norm(features, (2 * d,), state["layer_norm.weight"], state["layer_norm.bias"])
    x = F.linear(features, state["post_extract_proj.weight"], state["post_extract_proj.bias"])
    # positional conv: weight norm over dim 2, padding k // 2, SamePad drops the last frame
    v, g = state["encoder.pos_conv.0.weight_v"], state["encoder.pos_conv.0.weight_g"]
    weight = torch._weight_norm(v, g, 2)
    kernel = weight.shape[-1]
    conv = F.conv1d(x.transpose(1, 2), weight, state["encoder.pos_conv.0.bias"], padding=kernel // 2,
                    groups=d // v.shape[1])
    x = x + F.gelu(conv[..., :-1]).transpose(1, 2)
    x = x.transpose(0, 1)  # T, B, D as in fairseq
    layers = len({k.split(".")[2] for k in state if k.startswith("encoder.layers.")})
    for i in range(layers):
        p = f"encoder.layers.{i}."
        residual = x
        h = F.layer_norm(x, (d,), state[p + "self_attn_layer_norm.weight"], state[p + "self_attn_layer_norm.bias"])
        a = p + "self_attn."
        h, _ = F.multi_head_attention_forward(
            h, h, h, d, heads, torch.empty([0]),
            torch.cat([state[a + "q_proj.bias"], state[a + "k_proj.bias"], state[a + "v_proj.bias"]]),
            None, None, False, 0.0, state[a + "out_proj.weight"], state[a + "out_proj.bias"],
            training=False, need_weights=False, use_separate_proj_weight=True,
            q_proj_weight=state[a + "q_proj.weight"], k_proj_weight=state[a + "k_proj.weight"],
            v_proj_weight=state[a + "v_proj.weight"],
        )
        x = residual + h
        residual = x
        h = F.layer_norm(x, (d,), state[p + "final_layer_norm.weight"], state[p + "final_layer_norm.bias"])
        h = F.linear(F.gelu(F.linear(h, state[p + "fc1.weight"], state[p + "fc1.bias"])),
                     state[p + "fc2.weight"], state[p + "fc2.bias"])
        x = residual + h
    x = x.transpose(0, 1)
    return F.layer_norm(x, (d,), state["encoder.layer_norm.weight"], state["encoder.layer_norm.bias"])


def with_fake_fairseq(save):
    """Run ``save`` while a fake ``fairseq`` module provides config classes to pickle."""
    class FairseqConfig:
        def __init__(self):
            self.model = {"_name": "av_hubert", "encoder_layers": 2}

    class Payload:
        """An object whose unpickling would create a file: must never run."""

        def __init__(self, target):
            self.target = target

        def __reduce__(self):
            return open, (self.target, "w")  # os.* would be refused outright by torch

    names = ("fairseq", "fairseq.dataclass", "fairseq.dataclass.configs")
    assert not any(name in sys.modules for name in names)
    modules = {name: types.ModuleType(name) for name in names}
    module = modules[names[-1]]
    FairseqConfig.__module__ = Payload.__module__ = module.__name__
    FairseqConfig.__qualname__, Payload.__qualname__ = "FairseqConfig", "Payload"
    module.FairseqConfig, module.Payload = FairseqConfig, Payload
    sys.modules.update(modules)
    try:
        save(FairseqConfig, Payload)
    finally:
        for name in names:
            del sys.modules[name]


def save_fairseq_checkpoint(path, model_state: dict, payload_target: str, zipfile: bool = True) -> None:
    def save(config_class, payload_class):
        torch.save({
            "args": argparse.Namespace(arch="av_hubert", layers=2),
            "cfg": config_class(),
            "model": model_state,
            "extra_state": {"epoch": 4, "payload": payload_class(payload_target)},
            "optimizer_history": [{"criterion_name": "AVHubertCriterion"}],
        }, path, _use_new_zipfile_serialization=zipfile)

    with_fake_fairseq(save)


def pretraining_layout(state: dict) -> dict:
    """AVHubertModel's state dict: our keys plus the audio frontend and pre-training heads."""
    full = dict(state)
    full["feature_extractor_audio.proj.weight"] = torch.randn(DIMS.width, 104)
    full["feature_extractor_audio.proj.bias"] = torch.randn(DIMS.width)
    full["mask_emb"] = torch.randn(104)
    full["final_proj.weight"] = torch.randn(256, DIMS.width)
    full["final_proj.bias"] = torch.randn(256)
    full["label_embs_concat"] = torch.randn(500, 256)
    return full


@pytest.fixture(scope="module")
def state() -> dict:
    return randomised_state(DIMS)


@pytest.fixture(scope="module")
def mouths() -> torch.Tensor:
    return torch.randn(2, FRAMES, 88, 88, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize("zipfile", [True, False], ids=["zip", "legacy"])
def test_restricted_unpickler_skips_config_objects_and_never_runs_code(tmp_path, state, zipfile):
    target = tmp_path / "created_by_unpickling"
    path = tmp_path / "avhubert.pt"
    save_fairseq_checkpoint(path, pretraining_layout(state), str(target), zipfile)
    checkpoint = load_checkpoint(path)
    assert not target.exists()
    assert isinstance(checkpoint["cfg"], SkippedObject)
    assert checkpoint["cfg"].qualname == "fairseq.dataclass.configs.FairseqConfig"
    assert isinstance(checkpoint["args"], SkippedObject) and not vars(checkpoint["args"])
    assert isinstance(checkpoint["extra_state"]["payload"], SkippedObject)
    assert checkpoint["extra_state"]["epoch"] == 4
    torch.testing.assert_close(checkpoint["model"]["layer_norm.weight"], state["layer_norm.weight"])


def test_pretrained_checkpoint_matches_fairseq_forward(tmp_path, state, mouths):
    path = tmp_path / "large_vox_iter5.pt"
    save_fairseq_checkpoint(path, pretraining_layout(state), str(tmp_path / "x"))
    encoder = load_avhubert(path, heads=DIMS.heads).eval()
    assert encoder.dims == DIMS
    with torch.no_grad():
        ours = encoder(mouths)
        theirs = fairseq_forward(state, mouths, DIMS.heads)
    assert ours.shape == (2, FRAMES, DIMS.width)
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=0)


def test_finetuned_and_flamingo_layouts_load(tmp_path, state, mouths):
    expected = fairseq_forward(state, mouths, DIMS.heads)
    finetuned = {f"encoder.w2v_model.{k}": v for k, v in pretraining_layout(state).items()}
    finetuned["decoder.embed_tokens.weight"] = torch.randn(10, 8)
    path = tmp_path / "large_noise_pt_noise_ft_433h.pt"
    save_fairseq_checkpoint(path, finetuned, str(tmp_path / "x"))
    lightning = {f"model.encoder.video_model.w2v_model.{k}": v for k, v in state.items()}
    lightning["model.encoder.conv1.weight"] = torch.randn(4, 80, 3)
    flamingo = tmp_path / "whisper-flamingo.ckpt"
    torch.save({"state_dict": lightning, "hyper_parameters": {"lr": 1e-4}}, flamingo)
    for file in (path, flamingo):
        encoder = load_avhubert(file, heads=DIMS.heads).eval()
        with torch.no_grad():
            torch.testing.assert_close(encoder(mouths), expected, atol=1e-4, rtol=0)


def test_strict_loading_lists_bad_keys(tmp_path, state):
    broken = pretraining_layout(state)
    del broken["encoder.layers.1.fc2.bias"]
    broken["encoder.layers.0.self_attn.rotary.weight"] = torch.zeros(3)
    broken["post_extract_proj.bias"] = torch.zeros(5)
    path = tmp_path / "broken.pt"
    save_fairseq_checkpoint(path, broken, str(tmp_path / "x"))
    with pytest.raises(CheckpointError) as error:
        load_avhubert(path)
    message = str(error.value)
    for key in ("encoder.layers.1.fc2.bias", "encoder.layers.0.self_attn.rotary.weight", "post_extract_proj.bias"):
        assert key in message


def test_causal_mode_ignores_future_frames(state, mouths):
    encoder = AVHubertVisualEncoder(DIMS, causal=True)
    encoder.load_state_dict(state)
    encoder.train()  # batch norms must stay on running statistics
    assert not encoder.feature_extractor_video.resnet.frontend3D[1].training
    changed = mouths.clone()
    changed[:, 3:] = torch.randn_like(changed[:, 3:])
    with torch.no_grad():
        first, second = encoder(mouths), encoder(changed)
    torch.testing.assert_close(first[:, :3], second[:, :3], atol=1e-5, rtol=0)
    assert not torch.allclose(first[:, 3:], second[:, 3:])
    centred = AVHubertVisualEncoder(DIMS, causal=False).eval()
    centred.load_state_dict(state)
    with torch.no_grad():
        assert not torch.allclose(centred(mouths)[:, :3], centred(changed)[:, :3])


def test_causal_mode_refuses_batch_statistics():
    with pytest.raises(ValueError, match="frozen batch norms"):
        AVHubertVisualEncoder(DIMS, causal=True, frozen_batchnorm=False)


def test_mouth_rois_crop_the_lower_centre_and_normalise():
    faces = torch.full((1, 2, 112, 112), 0.421 * 255)
    faces[0, 0, 70:87, 48:65] = 255.0  # a bright patch around the mouth position (0.70, 0.50)
    faces[0, 1, :40] = 0.0  # eyes and forehead: outside the mouth region
    mouths = mouth_rois(faces, roi=(0.70, 0.50, 0.50))
    assert mouths.shape == (1, 2, 88, 88)
    assert mouths[0, 0, 44, 44] == pytest.approx((1 - 0.421) / 0.165, abs=1e-4)
    assert mouths[0, 0, :10].abs().max() < 1e-4 and mouths[0, 0, :, :10].abs().max() < 1e-4
    assert mouths[0, 1].abs().max() < 1e-4
    assert mouth_rois(faces, roi=(0.5, 0.5, 1.0)).shape == (1, 2, 88, 88)
    with pytest.raises(ValueError, match="does not fit"):
        mouth_rois(faces, roi=(0.9, 0.5, 0.5))
    torch.testing.assert_close(mouth_rois(faces), mouth_rois(faces, roi=mouth_roi(DEFAULT_CROP)))


def test_real_sizes_match_published_parameter_counts():
    """Base 103M and Large 325M parameters (AV-HuBERT paper, with its 104 -> D audio
    projection, which the video-only encoder leaves out). Built on the meta device only."""
    for size, published in (("base", 103e6), ("large", 325e6)):
        with torch.device("meta"):
            encoder = AVHubertVisualEncoder(AVHUBERT_SIZES[size])
        width = AVHUBERT_SIZES[size].width
        count = sum(p.numel() for p in encoder.parameters()) + 105 * width
        assert abs(count - published) / published < 0.005, (size, count)


def test_causal_encoder_streams_frame_by_frame_within_its_context(state):
    encoder = AVHubertVisualEncoder(DIMS, causal=True).eval()
    encoder.load_state_dict(state)
    set_context_frames(encoder, 4)
    mouths = torch.randn(2, 24, 88, 88, generator=torch.Generator().manual_seed(5))
    steps = stream_calls(encoder, [(mouths[:, t : t + 1],) for t in range(24)])
    with torch.no_grad():
        whole = encoder(mouths)
        early_changed = mouths.clone()
        early_changed[:, :4] = 0
        changed = encoder(early_changed)
    torch.testing.assert_close(torch.cat(steps, 1), whole, atol=1e-5, rtol=0)
    # the look-back is bounded: 4 (3D stem) + conv_pos // 2 + layers × (context − 1) = 14 frames here
    torch.testing.assert_close(changed[:, 4 + 14 :], whole[:, 4 + 14 :], atol=1e-5, rtol=0)
    assert not torch.allclose(changed[:, 4:8], whole[:, 4:8])
