"""TalkNet backbone: official key layout, strict loading, equivalence, causality, MFCCs."""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import batchnorms, stream_frame_by_frame

from vapmodel.backbones.checkpoints import CheckpointError
from vapmodel.backbones.streaming import set_context_frames
from vapmodel.backbones.talknet import TalkNet, TalkNetConfig, mfcc

OFFICIAL_PARAMETERS = 15_743_451


def official_layout(keys_path: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    entries = json.loads(keys_path.read_text())["keys"]
    return {key: (tuple(shape), dtype) for key, shape, dtype in entries}


def random_checkpoint(layout: dict[str, tuple[tuple[int, ...], str]], seed: int = 0) -> dict:
    """Random weights in the official layout, scaled so activations stay O(1)."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, (shape, dtype) in layout.items():
        name = key.rsplit(".", 1)[-1]
        if dtype == "torch.int64":
            state[key] = torch.tensor(7, dtype=torch.int64)
        elif name == "running_var":
            state[key] = torch.rand(shape, generator=gen) + 0.5
        elif shape == (1,):  # PReLU slope
            state[key] = torch.full(shape, 0.25)
        elif name == "gamma" or (name == "weight" and len(shape) == 1):
            state[key] = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        elif len(shape) >= 2 and name != "beta":
            state[key] = torch.randn(shape, generator=gen) / math.sqrt(math.prod(shape[1:]))
        else:
            state[key] = 0.1 * torch.randn(shape, generator=gen)
    return state


@pytest.fixture(scope="module")
def layout(talknet_keys_path: Path) -> dict:
    return official_layout(talknet_keys_path)


@pytest.fixture(scope="module")
def checkpoint(layout: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("talknet") / "pretrain_TalkSet.model"
    torch.save(random_checkpoint(layout), path)
    return path


def random_inputs(frames: int, batch: int = 1, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(batch, 4 * frames, 13, generator=gen) * 5
    faces = torch.rand(batch, frames, 112, 112, generator=gen) * 255
    return features, faces


# ---------------------------------------------------------------- literal official reference


def _bn(x, sd, prefix, eps=1e-5):
    return F.batch_norm(x, sd[f"{prefix}.running_mean"], sd[f"{prefix}.running_var"],
                        sd[f"{prefix}.weight"], sd[f"{prefix}.bias"], False, 0.0, eps)


def _official_audio(sd, x, blocks=(3, 4, 6, 3)):
    x = x.unsqueeze(1).transpose(2, 3)
    x = F.conv2d(x, sd["model.audioEncoder.conv1.weight"], stride=(2, 1), padding=3)
    x = F.relu(_bn(x, sd, "model.audioEncoder.bn1"))
    for layer, (count, stride) in enumerate(zip(blocks, (1, 2, 2, 1)), start=1):
        for index in range(count):
            p = f"model.audioEncoder.layer{layer}.{index}"
            s = stride if index == 0 else 1
            residual = x
            out = F.conv2d(x, sd[f"{p}.conv1.weight"], stride=s, padding=1)
            out = _bn(F.relu(out), sd, f"{p}.bn1")
            out = _bn(F.conv2d(out, sd[f"{p}.conv2.weight"], padding=1), sd, f"{p}.bn2")
            y = F.adaptive_avg_pool2d(out, 1).view(out.shape[0], out.shape[1])
            y = F.relu(F.linear(y, sd[f"{p}.se.fc.0.weight"], sd[f"{p}.se.fc.0.bias"]))
            y = torch.sigmoid(F.linear(y, sd[f"{p}.se.fc.2.weight"], sd[f"{p}.se.fc.2.bias"]))
            out = out * y.view(out.shape[0], out.shape[1], 1, 1)
            if f"{p}.downsample.0.weight" in sd:
                residual = F.conv2d(x, sd[f"{p}.downsample.0.weight"], stride=s)
                residual = _bn(residual, sd, f"{p}.downsample.1")
            x = F.relu(out + residual)
    x = torch.mean(x, dim=2, keepdim=True)
    return x.view(x.shape[0], x.shape[1], -1).transpose(1, 2)


def _official_resnet_layer(sd, p, x, stride):
    bn = lambda t, name: _bn(t, sd, f"{p}.{name}", eps=0.001)  # noqa: E731
    batch = F.relu(bn(F.conv2d(x, sd[f"{p}.conv1a.weight"], stride=stride, padding=1), "bn1a"))
    batch = F.conv2d(batch, sd[f"{p}.conv2a.weight"], padding=1)
    residual = x if stride == 1 else F.conv2d(x, sd[f"{p}.downsample.weight"], stride=stride)
    batch = batch + residual
    intermediate = batch
    batch = F.relu(bn(batch, "outbna"))
    batch = F.relu(bn(F.conv2d(batch, sd[f"{p}.conv1b.weight"], padding=1), "bn1b"))
    batch = F.conv2d(batch, sd[f"{p}.conv2b.weight"], padding=1)
    return F.relu(bn(batch + intermediate, "outbnb"))


def _official_global_layer_norm(y, gamma, beta):
    mean = y.mean(dim=1, keepdim=True).mean(dim=2, keepdim=True)
    var = (torch.pow(y - mean, 2)).mean(dim=1, keepdim=True).mean(dim=2, keepdim=True)
    return gamma * (y - mean) / torch.pow(var + 1e-8, 0.5) + beta


def _official_visual(sd, faces, tcn_blocks=5):
    B, T, W, H = faces.shape
    x = faces.view(B * T, 1, 1, W, H)
    x = (x / 255 - 0.4161) / 0.1688
    x = x.transpose(0, 1).transpose(1, 2)  # batch and time folded into one sequence
    batchsize = x.shape[0]
    x = F.conv3d(x, sd["model.visualFrontend.frontend3D.0.weight"], stride=(1, 2, 2), padding=(2, 3, 3))
    x = F.relu(_bn(x, sd, "model.visualFrontend.frontend3D.1", eps=0.001))
    x = F.max_pool3d(x, (1, 3, 3), (1, 2, 2), (0, 1, 1))
    x = x.transpose(1, 2)
    x = x.reshape(x.shape[0] * x.shape[1], x.shape[2], x.shape[3], x.shape[4])
    for layer, stride in zip(range(1, 5), (1, 2, 2, 2)):
        x = _official_resnet_layer(sd, f"model.visualFrontend.resnet.layer{layer}", x, stride)
    x = F.avg_pool2d(x, (4, 4), (1, 1))
    x = x.reshape(batchsize, -1, 512).transpose(1, 2).transpose(1, 2).transpose(0, 1)
    x = x.view(B, T, 512).transpose(1, 2)
    for block in range(tcn_blocks):
        p = f"model.visualTCN.net.{block}.net"
        out = _bn(F.relu(x), sd, f"{p}.1")
        out = F.conv1d(out, sd[f"{p}.2.weight"], padding=1, groups=512)
        out = F.prelu(out, sd[f"{p}.3.weight"])
        out = _official_global_layer_norm(out, sd[f"{p}.4.gamma"], sd[f"{p}.4.beta"])
        x = F.conv1d(out, sd[f"{p}.5.weight"]) + x
    p = "model.visualConv1D.net"
    x = F.conv1d(x, sd[f"{p}.0.weight"], sd[f"{p}.0.bias"], padding=2)
    x = F.relu(_bn(x, sd, f"{p}.1"))
    x = F.conv1d(x, sd[f"{p}.3.weight"], sd[f"{p}.3.bias"])
    return x.transpose(1, 2)


def _official_attention(sd, p, src, tar, heads=8):
    src, tar = src.transpose(0, 1), tar.transpose(0, 1)
    dim = src.shape[-1]
    src2 = F.multi_head_attention_forward(
        tar, src, src, dim, heads, sd[f"{p}.self_attn.in_proj_weight"],
        sd[f"{p}.self_attn.in_proj_bias"], None, None, False, 0.0,
        sd[f"{p}.self_attn.out_proj.weight"], sd[f"{p}.self_attn.out_proj.bias"],
        training=False, need_weights=False,
    )[0]
    src = F.layer_norm(src + src2, (dim,), sd[f"{p}.norm1.weight"], sd[f"{p}.norm1.bias"])
    ffn = F.linear(F.relu(F.linear(src, sd[f"{p}.linear1.weight"], sd[f"{p}.linear1.bias"])),
                   sd[f"{p}.linear2.weight"], sd[f"{p}.linear2.bias"])
    src = F.layer_norm(src + ffn, (dim,), sd[f"{p}.norm2.weight"], sd[f"{p}.norm2.bias"])
    return src.transpose(0, 1)


def official_talknet(sd, features, faces):
    """TalkNet-ASD inference in the official computation order: fused (B, T, 256), logits."""
    audio = _official_audio(sd, features)
    visual = _official_visual(sd, faces)
    audio_c = _official_attention(sd, "model.crossA2V", audio, visual)
    visual_c = _official_attention(sd, "model.crossV2A", visual, audio)
    both = torch.cat((audio_c, visual_c), 2)
    fused = _official_attention(sd, "model.selfAV", both, both)
    logits = F.linear(fused, sd["lossAV.FC.weight"], sd["lossAV.FC.bias"])
    return fused, logits


# ---------------------------------------------------------------- layout and loading


def test_module_matches_official_key_layout(layout):
    state = TalkNet(causal=False).state_dict()
    assert len(layout) == 487
    assert sorted(state) == sorted(layout)
    for key, (shape, dtype) in layout.items():
        assert tuple(state[key].shape) == shape, key
        assert str(state[key].dtype) == dtype, key


def test_parameter_count_of_model_part():
    network = TalkNet()
    assert sum(p.numel() for p in network.model.parameters()) == OFFICIAL_PARAMETERS


@pytest.mark.parametrize("wrap", ["", "module."])
def test_from_pretrained_loads_every_tensor(layout, tmp_path, wrap):
    state = random_checkpoint(layout, seed=3)
    path = tmp_path / "pretrain_AVA.model"
    torch.save({wrap + key: value for key, value in state.items()}, path)
    network = TalkNet.from_pretrained(path)
    assert not network.causal and not network.training
    loaded = network.state_dict()
    for key, value in state.items():
        assert torch.equal(loaded[key], value), key


def test_from_pretrained_lists_every_mismatch(layout, tmp_path):
    state = random_checkpoint(layout)
    del state["model.selfAV.norm1.weight"]
    state["model.extra.weight"] = torch.zeros(3)
    state["lossV.FC.weight"] = torch.zeros(2, 64)
    path = tmp_path / "broken.model"
    torch.save(state, path)
    with pytest.raises(CheckpointError) as error:
        TalkNet.from_pretrained(path)
    message = str(error.value)
    assert "1 missing" in message and "model.selfAV.norm1.weight" in message
    assert "1 unexpected" in message and "model.extra.weight" in message
    assert "1 mis-shaped" in message and "lossV.FC.weight: checkpoint (2, 64), model (2, 128)" in message


# ---------------------------------------------------------------- equivalence


def test_non_causal_reproduces_official_network(checkpoint):
    network = TalkNet.from_pretrained(checkpoint, causal=False)
    sd = torch.load(checkpoint, weights_only=True)
    features, faces = random_inputs(frames=6)
    with torch.no_grad():
        fused_ref, logits_ref = official_talknet(sd, features, faces)
        fused = network(features, faces)
        logits = network.asd_logits(features, faces)
    assert fused.shape == (1, 6, 256) and logits.shape == (1, 6, 2)
    torch.testing.assert_close(fused, fused_ref, atol=1e-4, rtol=0)
    torch.testing.assert_close(logits, logits_ref, atol=1e-4, rtol=0)


def test_batch_samples_do_not_leak(checkpoint):
    network = TalkNet.from_pretrained(checkpoint, causal=False)
    features, faces = random_inputs(frames=5, batch=2)
    with torch.no_grad():
        batched = network(features, faces)
        single = torch.cat([network(features[i : i + 1], faces[i : i + 1]) for i in range(2)])
        folded_ref = official_talknet(network.state_dict(), features, faces)[0]
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=0)
    # The official folding mixes the two samples at their border, which we do not reproduce.
    assert (folded_ref - single).abs().max() > 1e-3


# ---------------------------------------------------------------- causality


def future_perturbed(features, faces, t):
    gen = torch.Generator().manual_seed(9)
    features, faces = features.clone(), faces.clone()
    features[:, 4 * (t + 1) :] = torch.randn(features[:, 4 * (t + 1) :].shape, generator=gen) * 5
    faces[:, t + 1 :] = torch.rand(faces[:, t + 1 :].shape, generator=gen) * 255
    return features, faces


@pytest.mark.parametrize("t", [0, 4, 8])
def test_causal_outputs_ignore_the_future(t):
    torch.manual_seed(0)
    network = TalkNet(TalkNetConfig.tiny(), causal=True).eval()
    features, faces = random_inputs(frames=10)
    with torch.no_grad():
        before = network(features, faces)
        after = network(*future_perturbed(features, faces, t))
    torch.testing.assert_close(after[:, : t + 1], before[:, : t + 1], atol=1e-6, rtol=0)
    assert (after[:, t + 1 :] - before[:, t + 1 :]).abs().max() > 1e-3


def test_non_causal_mode_sees_the_future():
    torch.manual_seed(0)
    network = TalkNet(TalkNetConfig.tiny(), causal=False).eval()
    features, faces = random_inputs(frames=10)
    with torch.no_grad():
        before = network(features, faces)
        after = network(*future_perturbed(features, faces, 4))
    assert (after[:, :5] - before[:, :5]).abs().max() > 1e-4


def test_pretrained_weights_run_causally(checkpoint):
    network = TalkNet.from_pretrained(checkpoint, causal=True)
    assert network.causal
    features, faces = random_inputs(frames=6)
    with torch.no_grad():
        before = network(features, faces)
        after = network(*future_perturbed(features, faces, 2))
        non_causal = TalkNet.from_pretrained(checkpoint, causal=False)(features, faces)
    assert torch.isfinite(before).all()
    torch.testing.assert_close(after[:, :3], before[:, :3], atol=1e-6, rtol=0)
    assert (non_causal - before).abs().max() > 1e-3  # the switch really changes the computation


def test_batchnorm_stays_frozen_in_training():
    network = TalkNet.tiny().train()
    bns = batchnorms(network)
    assert bns and not any(m.training for m in bns)
    assert network.model.selfAV.dropout.training
    before = bns[0].running_mean.clone()
    network(*random_inputs(frames=4))
    assert torch.equal(bns[0].running_mean, before)


def test_batch_statistics_batchnorm_trains_its_statistics_and_inference_keeps_them():
    network = TalkNet(TalkNetConfig.tiny(), batchnorm="batch").train()
    norms = batchnorms(network)
    assert norms and all(m.training for m in norms)
    before = norms[0].running_mean.clone()
    network(*random_inputs(frames=4))
    assert not torch.equal(norms[0].running_mean, before)
    trained = {name: buffer.clone() for name, buffer in network.named_buffers()}
    network.eval()(*random_inputs(frames=4, seed=3))
    assert all(torch.equal(trained[name], buffer) for name, buffer in network.named_buffers())


def test_a_frozen_batchnorm_training_pass_is_causal_and_a_batch_statistics_one_is_not():
    """Why "batch" is a recorded setting: its training passes let frame t see later frames."""
    features, faces = random_inputs(frames=10)

    def leak(batchnorm: str) -> float:
        torch.manual_seed(0)
        network = TalkNet(TalkNetConfig.tiny(), causal=True, batchnorm=batchnorm).train()
        state = copy.deepcopy(network.state_dict())
        outputs = []
        for inputs in ((features, faces), future_perturbed(features, faces, 4)):
            network.load_state_dict(state)
            torch.manual_seed(1)  # the same dropout masks in both passes
            outputs.append(network(*inputs)[:, :5])
        return float((outputs[1] - outputs[0]).abs().max())

    assert leak("frozen") < 1e-6
    assert leak("batch") > 1e-4


def test_an_unknown_backbone_option_is_one_line_naming_it():
    from vapmodel.backbones import build_backbone

    with pytest.raises(ValueError, match="no option 'freeze_batchnorm'"):
        build_backbone("talknet", size="tiny", freeze_batchnorm=False)
    with pytest.raises(ValueError, match="batchnorm 'live'"):
        build_backbone("talknet", size="tiny", batchnorm="live")
    assert build_backbone("talknet", size="tiny", batchnorm="batch").batchnorm == "batch"


# ---------------------------------------------------------------- tiny config, MFCC, features


def test_tiny_forward_backward_is_fast():
    network = TalkNet.tiny().train()
    features, faces = random_inputs(frames=12, batch=2)
    start = time.perf_counter()
    out = network(features, faces)
    out.square().mean().backward()
    elapsed = time.perf_counter() - start
    assert out.shape == (2, 12, network.dim)
    # The official stride-1 layer1 keeps a 1×1 "downsample" conv that it never uses.
    unused = {"visualFrontend.resnet.layer1.downsample.weight"}
    without_grad = {n for n, p in network.model.named_parameters() if p.grad is None}
    assert without_grad == unused
    assert elapsed < 2.0


def test_mfcc_matches_python_speech_features():
    psf = pytest.importorskip("python_speech_features")
    rng = np.random.default_rng(0)
    samples = (rng.standard_normal((2, 16000)) * 4000).clip(-32768, 32767).astype(np.int16)
    samples[1, 3000:6000] = 0  # digital silence: zero-energy frames
    ours = mfcc(torch.from_numpy(samples / 32768.0))
    assert ours.shape == (2, 100, 13) and ours.dtype == torch.float32
    for row in range(2):
        ref = psf.mfcc(samples[row], 16000, numcep=13, winlen=0.025, winstep=0.010)
        assert ref.shape == (99, 13)
        np.testing.assert_allclose(ours[row, :99].numpy(), ref, atol=1e-4, rtol=1e-5)
        np.testing.assert_array_equal(ours[row, 99].numpy(), ours[row, 98].numpy())


def test_features_feed_encode():
    network = TalkNet.tiny().eval()
    audio = torch.randn(2, 640 * 5) * 0.1
    faces = torch.rand(2, 5, 112, 112) * 255
    features = network.features(audio, faces)
    assert features["mfcc"].shape == (2, 20, 13)
    assert torch.equal(features["mfcc"], TalkNet.mfcc(audio, causal=True))
    with torch.no_grad():
        torch.testing.assert_close(network(audio, faces), network.encode(**features))


def test_mismatched_lengths_are_rejected():
    network = TalkNet.tiny()
    with pytest.raises(ValueError, match="4 × 5"):
        network(torch.randn(1, 19, 13), torch.rand(1, 5, 112, 112))


def test_causal_mfcc_of_frame_t_reads_no_audio_after_frame_t():
    audio = torch.randn(1, 640 * 5) * 0.1
    later = audio.clone()
    later[:, 640 * 3 :] = torch.randn(1, 640 * 2)
    plain, causal = mfcc(audio, causal=False), mfcc(audio, causal=True)
    assert plain.shape == causal.shape == (1, 20, 13)
    torch.testing.assert_close(mfcc(later, causal=True)[:, :12], causal[:, :12], atol=0, rtol=0)
    assert not torch.equal(mfcc(later, causal=False)[:, :12], plain[:, :12])  # the 15 ms look-ahead
    delayed = torch.cat([torch.zeros(1, 240), audio], dim=1)  # 15 ms later
    assert torch.equal(causal, mfcc(delayed, n_video_frames=5))


# ---------------------------------------------------------------- bounded context, streaming


def test_bounded_context_forgets_inputs_older_than_the_receptive_field():
    torch.manual_seed(0)
    network = TalkNet.tiny(causal=True).eval()
    features, faces = random_inputs(frames=70)
    old_changed = features.clone(), faces.clone()
    old_changed[0][:, : 4 * 10] += 3.0  # frames 0..9
    old_changed[1][:, :10] = 255 - old_changed[1][:, :10]
    with torch.no_grad():
        unbounded = network(features, faces), network(*old_changed)
        set_context_frames(network, 3)  # tiny TalkNet then looks back < 40 frames
        bounded = network(features, faces), network(*old_changed)
    torch.testing.assert_close(bounded[1][:, 50:], bounded[0][:, 50:], atol=1e-6, rtol=0)
    assert (bounded[1][:, 10:15] - bounded[0][:, 10:15]).abs().max() > 1e-3
    assert (unbounded[1][:, 50:] - unbounded[0][:, 50:]).abs().max() > 1e-6  # cumulative statistics remember


def test_streamed_frames_equal_the_whole_sequence():
    torch.manual_seed(0)
    network = TalkNet.tiny(causal=True).eval()
    set_context_frames(network, 6)
    gen = torch.Generator().manual_seed(2)
    audio = torch.rand(2, 640 * 30, generator=gen) * 2 - 1
    faces = torch.rand(2, 30, 112, 112, generator=gen) * 255
    with torch.no_grad():
        whole = network(audio, faces)
    torch.testing.assert_close(stream_frame_by_frame(network, audio, faces), whole, atol=1e-5, rtol=0)
