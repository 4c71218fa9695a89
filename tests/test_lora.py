"""LoRA with peft on a backbone inside a model: targets, training, merging."""

from __future__ import annotations

import pytest
import torch
from peft.tuners.tuners_utils import BaseTunerLayer
from torch import nn

from vapmodel.backbones.base import Backbone
from vapmodel.backbones.causal import CausalConv2d
from vapmodel.backbones.talknet import TalkNet
from vapmodel.lora import apply_lora, lora_target_names, merge_lora, trainable_report

TALKNET_ATTENTION = [
    f"backbone.model.{name}.self_attn" for name in ("crossA2V", "crossV2A", "selfAV")
]


class TinyVAP(nn.Module):
    """A backbone shared by both speakers plus layers the model adds around it."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = TalkNet.tiny(causal=True)
        dim = self.backbone.dim
        # Also has a ``self_attn`` module: LoRA must leave it alone (it is not the backbone's).
        self.fusion = nn.TransformerEncoderLayer(2 * dim, 2, 4 * dim, dropout=0.0, batch_first=True)
        self.head = nn.Linear(2 * dim, 3)

    def forward(self, features: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        speakers = [self.backbone(features[:, i], faces[:, i]) for i in range(2)]
        return self.head(self.fusion(torch.cat(speakers, dim=-1)))


def inputs(frames: int = 6, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.randn(1, 2, 4 * frames, 13, generator=gen) * 5,
        torch.rand(1, 2, frames, 112, 112, generator=gen) * 255,
    )


def randomise_lora(model: nn.Module) -> None:
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0.0, 0.5)


@pytest.fixture
def model() -> TinyVAP:
    torch.manual_seed(0)
    return TinyVAP().eval()


def test_targets_are_the_backbone_attention_modules(model):
    assert sorted(lora_target_names(model)) == TALKNET_ATTENTION
    apply_lora(model, report=False)
    wrapped = sorted(n for n, m in model.named_modules() if isinstance(m, BaseTunerLayer))
    assert wrapped == sorted(
        TALKNET_ATTENTION + [f"{n}.base_layer.out_proj" for n in TALKNET_ATTENTION]
    )
    assert not isinstance(model.fusion.self_attn, BaseTunerLayer)


def test_rank_and_alpha_defaults_and_overrides(model):
    apply_lora(model, report=False)
    layer = model.backbone.model.selfAV.self_attn
    assert layer.r["default"] == TalkNet.lora_r == 16
    assert layer.scaling["default"] == TalkNet.lora_alpha / TalkNet.lora_r

    other = TinyVAP()
    apply_lora(other, r=4, alpha=8, report=False)
    layer = other.backbone.model.crossA2V.self_attn
    assert tuple(layer.lora_A["default"].weight.shape) == (4, other.backbone.config.stream_dim)
    assert layer.scaling["default"] == 2.0


def test_zero_init_keeps_output_and_nonzero_lora_changes_it(model):
    features, faces = inputs()
    with torch.no_grad():
        before = model(features, faces)
        apply_lora(model, report=False)
        torch.testing.assert_close(model(features, faces), before, atol=1e-6, rtol=0)
        randomise_lora(model)
        assert (model(features, faces) - before).abs().max() > 1e-2


@pytest.mark.parametrize("part", ["in_proj", "out_proj"])
def test_each_projection_adapter_is_effective(model, part):
    features, faces = inputs()
    apply_lora(model, report=False)
    with torch.no_grad():
        before = model(features, faces)
        for name, parameter in model.named_parameters():
            in_out_proj = ".out_proj." in name
            if "lora_B" in name and in_out_proj == (part == "out_proj"):
                parameter.normal_(0.0, 0.5)
        assert (model(features, faces) - before).abs().max() > 1e-2


def test_one_step_trains_exactly_the_intended_parameters(model):
    apply_lora(model, report=False)
    randomise_lora(model)  # with lora_B = 0 the lora_A gradients would be 0
    model.train()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    intended = {
        n for n, _ in model.named_parameters() if "lora_" in n or not n.startswith("backbone.")
    }
    assert trainable == intended
    assert any("lora_" in n for n in trainable) and "head.weight" in trainable
    before = {n: t.detach().clone() for n, t in model.state_dict(keep_vars=True).items()}

    optimiser = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    features, faces = inputs()
    model(features, faces).square().mean().backward()
    optimiser.step()

    after = dict(model.state_dict(keep_vars=True))
    change = {
        n: (after[n].detach().double() - before[n].double()).abs().max().item() for n in before
    }
    assert {n for n, c in change.items() if c > 1e-5} == intended
    # Frozen weights get no gradient; they move only by the float rounding of peft's
    # merge-before/unmerge-after each nn.MultiheadAttention call (about 1e-8).
    frozen = set(before) - intended
    assert all(change[n] < 1e-6 for n in frozen)
    assert all(p.grad is None for n, p in model.named_parameters() if n in frozen)
    assert all(change[n] == 0 for n in frozen if "running_" in n or "num_batches" in n)


def test_causality_survives_lora(model):
    apply_lora(model, report=False)
    randomise_lora(model)
    backbone = model.backbone
    features, faces = inputs(frames=8)
    features, faces = features[:, 0], faces[:, 0]
    future_features, future_faces = features.clone(), faces.clone()
    future_features[:, 16:] += 3.0
    future_faces[:, 4:] = 255 - future_faces[:, 4:]
    with torch.no_grad():
        torch.testing.assert_close(
            backbone(future_features, future_faces)[:, :4],
            backbone(features, faces)[:, :4],
            atol=1e-6,
            rtol=0,
        )


def test_merge_gives_same_output_and_official_layout(model):
    features, faces = inputs()
    apply_lora(model, report=False)
    randomise_lora(model)
    with torch.no_grad():
        adapted = model(features, faces)
        merge_lora(model)
        merged = model(features, faces)
    torch.testing.assert_close(merged, adapted, atol=1e-5, rtol=1e-5)
    assert not any(isinstance(m, BaseTunerLayer) for m in model.modules())
    assert isinstance(model.backbone.model.selfAV.self_attn, nn.MultiheadAttention)
    fresh = TalkNet.tiny()
    fresh.load_official_state_dict(model.backbone.state_dict())  # merged weights keep the layout
    assert not any(p.requires_grad for p in model.backbone.parameters())


def test_report_lists_trainable_parameters_per_module(model, capsys):
    apply_lora(model)
    printed = capsys.readouterr().out
    assert printed.strip() == trainable_report(model)
    lines = {line.split()[0]: line.split()[1:] for line in printed.splitlines()[1:]}
    lora = sum(p.numel() for n, p in model.named_parameters() if "lora_" in n)
    head = sum(p.numel() for p in model.head.parameters())
    assert lines["backbone.model"][0] == f"{lora:,}"
    assert lines["backbone.lossAV"][0] == "0"
    assert lines["head"] == [f"{head:,}", f"{head:,}"]


def test_model_without_backbone_is_rejected():
    with pytest.raises(ValueError, match="no Backbone"):
        apply_lora(nn.Linear(2, 2))


class ConvBackbone(Backbone):
    """A backbone whose LoRA target is a block of causal convs (time on axis 2, not the default)."""

    lora_targets = (r"encoder",)
    lora_r = 2
    lora_alpha = 4
    new_modules = ("proj",)

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(
            CausalConv2d(1, 4, 3, padding=1, time_dim=2),
            nn.ReLU(),
            CausalConv2d(4, 4, 5, padding=2, time_dim=2),
        )
        self.proj = nn.Linear(4, 3)

    def encode(self, x: torch.Tensor, state=None) -> torch.Tensor:  # (B, 1, T, F) -> (B, T, 3)
        return self.proj(self.encoder(x).mean(dim=3).transpose(1, 2))


def test_container_targets_and_causal_conv_adapters():
    torch.manual_seed(0)
    backbone = ConvBackbone()
    apply_lora(backbone, report=False)
    wrapped = sorted(n for n, m in backbone.named_modules() if isinstance(m, BaseTunerLayer))
    assert wrapped == ["encoder.0", "encoder.2"]
    trainable = {n for n, p in backbone.named_parameters() if p.requires_grad}
    assert trainable == {
        n for n, _ in backbone.named_parameters() if "lora_" in n or n.startswith("proj.")
    }
    randomise_lora(backbone)
    x = torch.randn(1, 1, 10, 6)
    future = x.clone()
    future[:, :, 6:] += 5.0
    with torch.no_grad():
        y, y2 = backbone.encode(x), backbone.encode(future)
    torch.testing.assert_close(y2[:, :6], y[:, :6], atol=1e-6, rtol=0)
    assert (y2[:, 6:] - y[:, 6:]).abs().max() > 1e-3


def test_target_patterns_match_prefixes_and_skip_nested_layers():
    network = TalkNet.tiny()
    with pytest.warns(UserWarning, match="'nothing' matches no module"):
        names = lora_target_names(network, targets=(r"model\.selfAV", "nothing"))
    # linear1/linear2 are Linear layers of the block; the attention's out_proj comes with it.
    assert sorted(names) == ["model.selfAV.linear1", "model.selfAV.linear2", "model.selfAV.self_attn"]
    with pytest.raises(ValueError, match="matches the LoRA targets"):
        lora_target_names(network, targets=("nothing",))
