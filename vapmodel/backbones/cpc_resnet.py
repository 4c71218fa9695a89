"""CPC + 3D-ResNet-18: the audio-visual baseline backbone.

Audio: the CPC encoder used by VAP (facebookresearch/CPC_audio key layout, as in the
``60k_epoch4-d0f474de.pt`` checkpoint: a 5-layer strided conv encoder with per-frame
channel norm, 160x downsampling to 100 Hz, then a GRU/LSTM context network). Video: a 3D
ResNet-18 in torchvision's ``r3d_18`` key layout, built here without torchvision. The two
streams meet by cross-attention (audio queries, video keys) at the 25 Hz video rate.

Two deliberate changes from the originals, both weight-compatible:
- the ResNet keeps full temporal resolution (temporal stride 1 everywhere; strides are not
  stored in the weights), so there is one visual feature per video frame;
- in causal mode every temporal convolution is padded on the left only, so no output at
  frame t depends on a later input. CPC's context network is a forward RNN (causal
  already); in causal mode its output at frame t is the RNN run from a zero state over the
  last ``cpc_window`` frames only (128 frames = 1.28 s, the window CPC was trained on), so
  what a frame sees does not depend on where its window or stream started.

Every causal layer runs incrementally too, its stream state passed in explicitly (see
:mod:`.streaming`); the fusion's attention
sees the last ``context_frames`` video frames once MM-VAP sets a context limit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.constants import SAMPLES_PER_FRAME
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.causal import CausalConv1d, CausalConv3d, set_causal
from vapmodel.backbones.checkpoints import load_checkpoint, load_state_dict_strict, state_dict_of
from vapmodel.backbones.streaming import (
    Stateful,
    StepState,
    multihead_attention,
    run_layer,
    run_layers,
    with_history,
)

CPC_DOWNSAMPLING = 160  # audio samples per CPC frame (100 Hz at 16 kHz)
CPC_FRAMES_PER_VIDEO_FRAME = SAMPLES_PER_FRAME // CPC_DOWNSAMPLING  # 4
# Kinetics-400 normalisation used to pretrain torchvision's r3d_18 (RGB order).
KINETICS_MEAN = (0.43216, 0.394666, 0.37645)
KINETICS_STD = (0.22803, 0.22145, 0.216989)


@dataclass(frozen=True)
class CPCResNetConfig:
    """Sizes of the baseline. Defaults are the pretrained sizes; :meth:`tiny` is for tests."""

    cpc_hidden: int = 256
    cpc_context: int = 256
    cpc_layers: int = 2
    cpc_rnn: str = "GRU"  # "GRU" or "LSTM", as stored in the CPC checkpoint config
    cpc_window: int = 128  # causal mode: CPC frames the context network runs over (CPC's 1.28 s)
    resnet_widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    fusion_heads: int = 8
    dim: int = 256
    dropout: float = 0.1
    causal: bool = True

    @classmethod
    def tiny(cls, causal: bool = True) -> CPCResNetConfig:
        """A configuration that runs forward and backward on a CPU in well under a second."""
        return cls(
            cpc_hidden=16,
            cpc_context=16,
            cpc_layers=1,
            resnet_widths=(4, 8, 8, 16),
            fusion_heads=2,
            dim=32,
            causal=causal,
        )


# --- CPC audio encoder -----------------------------------------------------------------


class ChannelNorm(nn.Module):
    """CPC's per-frame normalisation over channels (unbiased variance), affine (1, C, 1)."""

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, channels, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:  # x: (B, C, L)
        mean = x.mean(dim=1, keepdim=True)
        var = x.var(dim=1, keepdim=True)
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias


class CPCEncoder(Stateful, nn.Module):
    """Five strided convolutions, each followed by channel norm and ReLU (160x downsampling)."""

    LAYERS = ((10, 5, 3), (8, 4, 2), (4, 2, 1), (4, 2, 1), (4, 2, 1))  # kernel, stride, pad

    def __init__(self, hidden: int) -> None:
        super().__init__()
        for i, (kernel, stride, pad) in enumerate(self.LAYERS):
            cin = 1 if i == 0 else hidden
            setattr(self, f"conv{i}", CausalConv1d(cin, hidden, kernel, stride=stride, padding=pad))
            setattr(self, f"batchNorm{i}", ChannelNorm(hidden))

    def forward(self, audio: Tensor, state: StepState | None = None) -> Tensor:  # (B, 1, S) -> (B, C, S / 160)
        x = audio
        for i in range(len(self.LAYERS)):
            x = F.relu(getattr(self, f"batchNorm{i}")(run_layer(getattr(self, f"conv{i}"), x, state)))
        return x


class CPCContext(Stateful, nn.Module):
    """CPC's autoregressive context network (forward GRU or LSTM), key ``baseNet``.

    Non-causal (official): one run over the whole sequence. Causal: output t is the run from
    a zero state over frames t − window + 1 … t, a bounded receptive field that a stream
    keeps as its last ``window − 1`` inputs (exact, at ``window`` times the recurrent cost).
    """

    WINDOW_BATCH = 512  # windows per recurrent call: bounds the memory of the unfolded input

    def __init__(self, hidden: int, context: int, layers: int, rnn: str, window: int) -> None:
        super().__init__()
        kinds = {"GRU": nn.GRU, "LSTM": nn.LSTM}
        if rnn not in kinds:
            raise ValueError(f"CPC context network must be GRU or LSTM, got {rnn!r}")
        self.baseNet = kinds[rnn](hidden, context, num_layers=layers, batch_first=True)
        self.window = window
        self.causal = True

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:  # (B, L, C) -> (B, L, context)
        return self._windowed(x, state) if self.causal else self.baseNet(x)[0]

    def _windowed(self, x: Tensor, state: StepState | None) -> Tensor:
        window = self.window
        joined = with_history(state, self.state_key, x, dim=1, keep=window - 1)
        first = joined.shape[1] - x.shape[1]  # where the new frames start
        # Frames less than a window from the start of the sequence: one run from frame 0.
        n_short = max(0, min(joined.shape[1], window - 1) - first)
        parts = [self.baseNet(joined[:, : first + n_short])[0][:, first:]] if n_short else []
        if n_short < x.shape[1]:
            windows = joined.unfold(1, window, 1)[:, first + n_short - window + 1 :]  # (B, n, C, window)
            step = max(1, self.WINDOW_BATCH // x.shape[0])
            for start in range(0, windows.shape[1], step):
                part = windows[:, start : start + step]
                flat = part.permute(0, 1, 3, 2).reshape(-1, window, x.shape[2])
                parts.append(self.baseNet(flat)[0][:, -1].view(x.shape[0], part.shape[1], -1))
        return torch.cat(parts, dim=1)


class CPC(Stateful, nn.Module):
    """CPC model with the CPC_audio names: ``gEncoder`` (conv encoder), ``gAR`` (context)."""

    def __init__(self, config: CPCResNetConfig) -> None:
        super().__init__()
        self.gEncoder = CPCEncoder(config.cpc_hidden)
        self.gAR = CPCContext(config.cpc_hidden, config.cpc_context, config.cpc_layers, config.cpc_rnn,
                              config.cpc_window)

    def forward(self, audio: Tensor, state: StepState | None = None) -> Tensor:  # (B, S) -> (B, S / 160, context)
        encoded = run_layer(self.gEncoder, audio.unsqueeze(1), state).transpose(1, 2)
        return run_layer(self.gAR, encoded, state)


# --- 3D ResNet-18 (torchvision r3d_18 layout) --------------------------------------------


class BasicBlock3d(Stateful, nn.Module):
    """r3d_18 basic block: conv1 (conv-BN-ReLU), conv2 (conv-BN), residual, ReLU."""

    def __init__(self, cin: int, cout: int, spatial_stride: int) -> None:
        super().__init__()
        stride = (1, spatial_stride, spatial_stride)
        self.conv1 = nn.Sequential(
            CausalConv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)
        )
        self.conv2 = nn.Sequential(CausalConv3d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm3d(cout))
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if spatial_stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv3d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm3d(cout)
            )

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu(run_layers(self.conv2, run_layers(self.conv1, x, state), state) + residual)


class R3D18(Stateful, nn.Module):
    """3D ResNet-18 with torchvision's r3d_18 parameter names; one 512-d vector per frame."""

    def __init__(self, widths: tuple[int, int, int, int] = (64, 128, 256, 512)) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            CausalConv3d(3, widths[0], (3, 7, 7), stride=(1, 2, 2), padding=(1, 3, 3), bias=False),
            nn.BatchNorm3d(widths[0]),
            nn.ReLU(inplace=True),
        )
        cin = widths[0]
        for i, width in enumerate(widths):
            stride = 1 if i == 0 else 2
            layer = nn.Sequential(BasicBlock3d(cin, width, stride), BasicBlock3d(width, width, 1))
            setattr(self, f"layer{i + 1}", layer)
            cin = width
        self.fc = nn.Linear(widths[-1], 400)  # Kinetics head: kept for strict loading, unused
        self.out_dim = widths[-1]

    def forward(self, clip: Tensor, state: StepState | None = None) -> Tensor:  # (B, 3, T, H, W) -> (B, T, C)
        x = run_layers(self.stem, clip, state)
        for i in range(1, 5):
            x = run_layers(getattr(self, f"layer{i}"), x, state)
        return x.mean(dim=(3, 4)).transpose(1, 2)


# --- fusion and the backbone --------------------------------------------------------------


class CrossAttentionFusion(Stateful, nn.Module):
    """Audio queries attend to past-and-present video frames; post-LN residual + FFN."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)
        self.context_frames: int | None = None

    def forward(self, audio: Tensor, video: Tensor, causal: bool, state: StepState | None = None) -> Tensor:
        if causal:
            attended = multihead_attention(self.attn, audio, video, self.context_frames, state, self.state_key)
        else:
            attended = self.attn(audio, video, video, need_weights=False)[0]
        x = self.norm1(audio + self.dropout(attended))
        return self.norm2(x + self.dropout(self.ffn(x)))


class CPCResNet(Backbone):
    """The CPC + 3D-ResNet-18 baseline behind the :class:`Backbone` interface."""

    def __init__(self, config: CPCResNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or CPCResNetConfig()
        c = self.config
        self.dim = c.dim
        self.cpc = CPC(c)
        self.resnet = R3D18(c.resnet_widths)
        self.audio_proj = nn.Linear(CPC_FRAMES_PER_VIDEO_FRAME * c.cpc_context, c.dim)
        self.video_proj = nn.Linear(self.resnet.out_dim, c.dim)
        self.fusion = CrossAttentionFusion(c.dim, c.fusion_heads, c.dropout)
        self.register_buffer("face_mean", torch.tensor(KINETICS_MEAN).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("face_std", torch.tensor(KINETICS_STD).view(1, 3, 1, 1, 1), persistent=False)
        self.set_causal(c.causal)

    # CPC's conv encoder and the two deepest ResNet stages; the GRU/LSTM stays frozen
    # (peft has no LoRA for recurrent layers). The layers added here train fully.
    lora_targets = (r"cpc\.gEncoder\.conv\d", r"resnet\.layer[34]")
    lora_r = 8
    lora_alpha = 16
    new_modules = ("audio_proj", "video_proj", "fusion")
    streams = True

    def set_causal(self, causal: bool) -> None:
        """Switch every temporal convolution and the fusion mask between causal and not."""
        set_causal(self, causal)

    @classmethod
    def from_pretrained(
        cls,
        cpc_path: str | Path | None = None,
        r3d_path: str | Path | None = None,
        config: CPCResNetConfig | None = None,
    ) -> CPCResNet:
        """Build the baseline and load a CPC and/or an r3d_18 checkpoint strictly.

        The CPC checkpoint's stored config (``hiddenEncoder``, ``hiddenGar``, ``nLevelsGRU``,
        ``arMode``) sets the audio sizes; mismatching keys or shapes raise with the full list.
        """
        config = config or CPCResNetConfig()
        cpc_weights = None
        if cpc_path is not None:
            cpc_config, cpc_weights = read_cpc_checkpoint(cpc_path)
            config = replace(config, **cpc_config)
        model = cls(config)
        if cpc_weights is not None:
            load_state_dict_strict(model.cpc, cpc_weights, source=str(cpc_path))
        if r3d_path is not None:
            load_state_dict_strict(model.resnet, state_dict_of(load_checkpoint(r3d_path)), source=str(r3d_path))
        return model

    def features(self, audio: Tensor, faces: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        """Raw audio (B, S) and Kinetics-normalised 3-channel clips (B, 3, T, H, W)."""
        clip = (faces.float() / 255.0).unsqueeze(1).expand(-1, 3, -1, -1, -1)
        return {"audio": audio.float(), "clip": (clip - self.face_mean) / self.face_std}

    def encode(self, audio: Tensor, clip: Tensor, state: StepState | None = None) -> Tensor:
        frames = clip.shape[2]
        if audio.shape[1] != frames * SAMPLES_PER_FRAME:
            raise ValueError(
                f"audio has {audio.shape[1]} samples for {frames} video frames; "
                f"expected {frames * SAMPLES_PER_FRAME} ({SAMPLES_PER_FRAME} per frame)"
            )
        cpc = run_layer(self.cpc, audio, state)  # (B, 4T, C) at 100 Hz
        audio_frames = cpc.reshape(cpc.shape[0], frames, -1)  # 4 CPC frames per video frame
        a = self.audio_proj(audio_frames)
        v = self.video_proj(run_layer(self.resnet, clip, state))
        return self.fusion(a, v, self.causal, state)


def read_cpc_checkpoint(path: str | Path) -> tuple[dict, dict[str, Tensor]]:
    """Sizes and weights from a CPC_audio checkpoint (``{"config", "weights"}``) or a state dict."""
    checkpoint = load_checkpoint(path)
    weights = state_dict_of(checkpoint)
    stored = checkpoint.get("config", {}) if isinstance(checkpoint, Mapping) else {}
    sizes = {}
    for ours, theirs in (("cpc_hidden", "hiddenEncoder"), ("cpc_context", "hiddenGar"),
                         ("cpc_layers", "nLevelsGRU"), ("cpc_rnn", "arMode")):
        if theirs in stored:
            sizes[ours] = stored[theirs]
    if "gEncoder.conv0.weight" in weights and "cpc_hidden" not in sizes:
        sizes["cpc_hidden"] = weights["gEncoder.conv0.weight"].shape[0]
    return sizes, weights

