"""CPC + 3D-ResNet-18 baseline: key layouts, strict loading, equivalence, causality."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from helpers import stream_calls, stream_frame_by_frame

from vapmodel.backbones.checkpoints import CheckpointError
from vapmodel.backbones.cpc_resnet import R3D18, CPCContext, CPCResNet, CPCResNetConfig
from vapmodel.backbones.streaming import set_context_frames
from vapmodel.lora import apply_lora, lora_target_names

T = 6  # video frames in the tiny inputs


def torchvision_r3d18_layout() -> dict[str, tuple[int, ...]]:
    """Key -> shape of torchvision's r3d_18 state dict, written out from its published layout."""
    layout: dict[str, tuple[int, ...]] = {}

    def bn(prefix: str, c: int) -> None:
        for name in ("weight", "bias", "running_mean", "running_var"):
            layout[f"{prefix}.{name}"] = (c,)
        layout[f"{prefix}.num_batches_tracked"] = ()

    layout["stem.0.weight"] = (64, 3, 3, 7, 7)
    bn("stem.1", 64)
    cin = 64
    for i, c in enumerate((64, 128, 256, 512), start=1):
        for block in (0, 1):
            b_in = cin if block == 0 else c
            layout[f"layer{i}.{block}.conv1.0.weight"] = (c, b_in, 3, 3, 3)
            bn(f"layer{i}.{block}.conv1.1", c)
            layout[f"layer{i}.{block}.conv2.0.weight"] = (c, c, 3, 3, 3)
            bn(f"layer{i}.{block}.conv2.1", c)
            if block == 0 and i > 1:
                layout[f"layer{i}.0.downsample.0.weight"] = (c, cin, 1, 1, 1)
                bn(f"layer{i}.0.downsample.1", c)
        cin = c
    layout["fc.weight"] = (400, 512)
    layout["fc.bias"] = (400,)
    return layout


def cpc_layout(hidden: int, context: int, layers: int, rnn: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a CPC_audio CPCModel state dict (gEncoder + gAR)."""
    layout: dict[str, tuple[int, ...]] = {}
    for i, k in enumerate((10, 8, 4, 4, 4)):
        layout[f"gEncoder.conv{i}.weight"] = (hidden, 1 if i == 0 else hidden, k)
        layout[f"gEncoder.conv{i}.bias"] = (hidden,)
        layout[f"gEncoder.batchNorm{i}.weight"] = (1, hidden, 1)
        layout[f"gEncoder.batchNorm{i}.bias"] = (1, hidden, 1)
    gates = {"GRU": 3, "LSTM": 4}[rnn]
    for layer in range(layers):
        cin = hidden if layer == 0 else context
        layout[f"gAR.baseNet.weight_ih_l{layer}"] = (gates * context, cin)
        layout[f"gAR.baseNet.weight_hh_l{layer}"] = (gates * context, context)
        layout[f"gAR.baseNet.bias_ih_l{layer}"] = (gates * context,)
        layout[f"gAR.baseNet.bias_hh_l{layer}"] = (gates * context,)
    return layout


def random_state(layout: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in layout.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=g) + 0.5
        else:
            state[key] = torch.randn(shape, generator=g) * 0.1
    return state


def tiny_inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    audio = torch.randn(2, 640 * T, generator=g) * 0.1
    faces = torch.randint(0, 256, (2, T, 112, 112), generator=g).float()
    return audio, faces


def test_r3d18_matches_torchvision_key_layout_and_size():
    model = R3D18()
    expected = torchvision_r3d18_layout()
    got = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    assert got == expected
    assert sum(p.numel() for p in model.parameters()) == 33_371_472  # torchvision's r3d_18


def test_cpc_checkpoint_sets_sizes_and_loads_strictly(tmp_path):
    layout = cpc_layout(hidden=24, context=20, layers=2, rnn="LSTM")
    weights = random_state(layout)
    path = tmp_path / "cpc.pt"
    config = {"hiddenEncoder": 24, "hiddenGar": 20, "nLevelsGRU": 2, "arMode": "LSTM"}
    torch.save({"config": config, "weights": weights, "epoch": 4}, path)
    small = CPCResNetConfig.tiny()
    model = CPCResNet.from_pretrained(cpc_path=path, config=small)
    assert model.config.cpc_hidden == 24 and model.config.cpc_rnn == "LSTM"
    for key, value in weights.items():
        assert torch.equal(model.cpc.state_dict()[key], value)


def test_cpc_checkpoint_errors_list_bad_keys(tmp_path):
    weights = random_state(cpc_layout(16, 16, 1, "GRU"))
    del weights["gEncoder.conv3.bias"]
    weights["gEncoder.conv0.weight"] = torch.zeros(16, 1, 9)
    weights["gAR.extra"] = torch.zeros(1)
    path = tmp_path / "bad.pt"
    torch.save({"config": {"hiddenEncoder": 16, "hiddenGar": 16, "nLevelsGRU": 1}, "weights": weights}, path)
    with pytest.raises(CheckpointError) as info:
        CPCResNet.from_pretrained(cpc_path=path, config=CPCResNetConfig.tiny())
    message = str(info.value)
    assert "gEncoder.conv3.bias" in message
    assert "gEncoder.conv0.weight" in message and "(16, 1, 9)" in message
    assert "gAR.extra" in message


def test_r3d_checkpoint_loads_strictly(tmp_path):
    path = tmp_path / "r3d_18.pth"
    state = random_state(torchvision_r3d18_layout())
    torch.save(state, path)
    model = CPCResNet.from_pretrained(r3d_path=path, config=CPCResNetConfig(cpc_hidden=8, cpc_context=8))
    assert torch.equal(model.resnet.state_dict()["layer4.1.conv2.0.weight"], state["layer4.1.conv2.0.weight"])


def reference_cpc(weights: dict[str, torch.Tensor], audio: torch.Tensor, hidden: int) -> torch.Tensor:
    """CPC_audio's forward written out: symmetric padding, channel norm, ReLU, then a GRU."""
    x = audio.unsqueeze(1)
    for i, (stride, pad) in enumerate(((5, 3), (4, 2), (2, 1), (2, 1), (2, 1))):
        x = F.conv1d(x, weights[f"gEncoder.conv{i}.weight"], weights[f"gEncoder.conv{i}.bias"], stride, pad)
        x = (x - x.mean(1, keepdim=True)) / torch.sqrt(x.var(1, keepdim=True) + 1e-5)
        x = F.relu(x * weights[f"gEncoder.batchNorm{i}.weight"] + weights[f"gEncoder.batchNorm{i}.bias"])
    gru = torch.nn.GRU(hidden, hidden, batch_first=True)
    gru.load_state_dict({k.removeprefix("gAR.baseNet."): v for k, v in weights.items() if k.startswith("gAR.")})
    return gru(x.transpose(1, 2))[0]


def test_non_causal_cpc_reproduces_the_original_computation():
    config = CPCResNetConfig.tiny(causal=False)
    weights = random_state(cpc_layout(config.cpc_hidden, config.cpc_context, 1, "GRU"))
    model = CPCResNet(config).eval()
    model.cpc.load_state_dict(weights)
    audio, _ = tiny_inputs()
    with torch.no_grad():
        ours = model.cpc(audio)
        theirs = reference_cpc(weights, audio, config.cpc_hidden)
    assert ours.shape == (2, 4 * T, config.cpc_context)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cut", [1, 3, 5])
def test_causal_outputs_ignore_future_audio_and_faces(cut):
    model = CPCResNet(CPCResNetConfig.tiny()).eval()
    audio, faces = tiny_inputs()
    changed_audio, changed_faces = audio.clone(), faces.clone()
    changed_audio[:, 640 * cut:] = torch.randn_like(changed_audio[:, 640 * cut:])
    changed_faces[:, cut:] = 255 - changed_faces[:, cut:]
    with torch.no_grad():
        before, after = model(audio, faces), model(changed_audio, changed_faces)
    torch.testing.assert_close(before[:, :cut], after[:, :cut], atol=1e-6, rtol=0)
    assert (before[:, cut:] - after[:, cut:]).abs().max() > 1e-4


def test_non_causal_mode_sees_the_future():
    model = CPCResNet(CPCResNetConfig.tiny(causal=False)).eval()
    audio, faces = tiny_inputs()
    changed = faces.clone()
    changed[:, 4:] = 0
    with torch.no_grad():
        assert (model(audio, faces)[:, :4] - model(audio, changed)[:, :4]).abs().max() > 1e-5


def test_tiny_forward_backward_and_input_checks():
    model = CPCResNet(CPCResNetConfig.tiny())
    audio, faces = tiny_inputs()
    out = model(audio, faces)
    assert out.shape == (2, T, model.dim)
    out.square().mean().backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert no_grad == ["resnet.fc.weight", "resnet.fc.bias"]  # the unused Kinetics head
    with pytest.raises(ValueError, match="640 per frame"):
        model(audio[:, :-10], faces)


def test_training_mode_keeps_batchnorm_statistics_frozen_and_causal():
    model = CPCResNet(CPCResNetConfig.tiny()).train()
    model.fusion.dropout.p = 0.0
    model.fusion.attn.dropout = 0.0
    running = model.resnet.stem[1].running_mean.clone()
    audio, faces = tiny_inputs()
    changed = faces.clone()
    changed[:, 3:] = 0
    before, after = model(audio, faces), model(audio, changed)
    assert torch.equal(model.resnet.stem[1].running_mean, running)
    torch.testing.assert_close(before[:, :3], after[:, :3], atol=1e-6, rtol=0)


def test_lora_adapts_encoder_convs_and_keeps_new_layers_trainable():
    model = CPCResNet(CPCResNetConfig.tiny())
    targets = lora_target_names(model)
    assert {f"cpc.gEncoder.conv{i}" for i in range(5)} <= set(targets)
    assert any(name.startswith("resnet.layer4") for name in targets)
    apply_lora(model, report=False)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert any("lora_" in n for n in trainable)
    assert {"audio_proj.weight", "video_proj.weight"} <= {n.split("base_layer.")[-1] for n in trainable}
    assert not any(n.startswith("cpc.gAR") for n in trainable)


def test_causal_context_network_runs_over_the_last_window_only_and_streams():
    torch.manual_seed(0)
    context = CPCContext(4, 6, 2, "GRU", window=8).eval()
    x = torch.randn(2, 40, 4)
    with torch.no_grad():
        ours = context(x)
        expected = torch.stack([context.baseNet(x[:, max(0, t - 7) : t + 1])[0][:, -1] for t in range(40)], dim=1)
        steps = stream_calls(context, [(x[:, start : start + 4],) for start in range(0, 40, 4)])  # a video frame each
        context.causal = False
        official = context(x)
    torch.testing.assert_close(ours, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.cat(steps, 1), ours, atol=1e-6, rtol=0)
    assert not torch.allclose(official[:, 8:], ours[:, 8:])  # the official run remembers everything


def test_backbone_streams_frame_by_frame():
    model = CPCResNet(CPCResNetConfig.tiny()).eval()
    set_context_frames(model, 5)
    gen = torch.Generator().manual_seed(3)
    audio = torch.randn(2, 640 * 40, generator=gen) * 0.3
    faces = torch.randint(0, 256, (2, 40, 112, 112), generator=gen).float()
    with torch.no_grad():
        whole = model(audio, faces)
    torch.testing.assert_close(stream_frame_by_frame(model, audio, faces), whole, atol=1e-5, rtol=0)
