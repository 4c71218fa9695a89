"""TalkNet-ASD (Tao et al., 2021) as an MM-VAP backbone, loadable from the official weights.

The module tree mirrors the official checkpoint (``model.audioEncoder``, ``model.
visualFrontend``, ``model.visualTCN``, ``model.visualConv1D``, ``model.crossA2V``,
``model.crossV2A``, ``model.selfAV``, heads ``lossAV``/``lossA``/``lossV``), so
``pretrain_TalkSet.model`` / ``pretrain_AVA.model`` load key for key, strictly.

Differences from the official code, both deliberate:

- Samples of a batch are processed separately (the official visual frontend folds batch
  and time into one sequence, so neighbouring samples leak into each other's 3D conv).
- ``causal=True`` (the MM-VAP default) makes every output frame t depend only on inputs up
  to frame t: temporal convolutions are padded on the left only, the squeeze-excitation
  pool and the global layer norm use running statistics, and the three attention layers
  are masked; with a context limit (``context_frames``, set by MM-VAP) the statistics and
  the attention see only the last ``context_frames`` frames. The same weights load in
  both modes. Every causal layer also runs incrementally, its stream state passed in
  explicitly (see :mod:`.streaming`).

Input: MFCCs (B, 4T, 13) at 100 Hz (see :meth:`TalkNet.mfcc`) and grayscale faces
(B, T, 112, 112) in 0–255 at 25 fps. Output: the fused audio-visual embedding (B, T, 256).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.constants import SAMPLE_RATE, SAMPLES_PER_FRAME

from .base import Backbone
from .causal import CausalConv1d, CausalConv2d, CausalConv3d, GlobalLayerNorm, set_causal
from .checkpoints import CheckpointError, load_checkpoint, load_state_dict_strict
from .speed import ChannelsLastMaxPool3d
from .streaming import (
    Stateful,
    StepState,
    multihead_attention,
    run_layer,
    run_layers,
    windowed_mean,
    with_history,
)

__all__ = ["TalkNet", "TalkNetConfig", "mfcc"]

FACE_MEAN = 0.4161
FACE_STD = 0.1688
MFCC_PER_FRAME = 4  # 100 Hz MFCCs per 25 fps video frame
INT16_SCALE = 32768.0


@dataclass(frozen=True)
class TalkNetConfig:
    """Layer sizes; the defaults are the official TalkNet-ASD (15,743,451 parameters)."""

    audio_blocks: tuple[int, int, int, int] = (3, 4, 6, 3)
    audio_channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    visual_channels: tuple[int, int, int, int] = (64, 128, 256, 512)
    tcn_blocks: int = 5
    visual_hidden: int = 256
    heads: int = 8
    se_reduction: int = 8
    dropout: float = 0.1

    @property
    def stream_dim(self) -> int:
        """Width of each of the audio and visual streams (128 in TalkNet)."""
        return self.audio_channels[-1]

    @property
    def dim(self) -> int:
        """Width of the fused embedding (256 in TalkNet)."""
        return 2 * self.stream_dim

    @classmethod
    def tiny(cls) -> TalkNetConfig:
        """A few-thousand-parameter TalkNet for tests (forward + backward in ~0.1 s on CPU)."""
        return cls(
            audio_blocks=(1, 1, 1, 1),
            audio_channels=(4, 8, 8, 16),
            visual_channels=(4, 8, 8, 16),
            tcn_blocks=2,
            visual_hidden=16,
            heads=2,
            se_reduction=2,
        )


# ---------------------------------------------------------------------------- MFCC


def _hz_to_mel(hz: Tensor) -> Tensor:
    return 2595.0 * torch.log10(1.0 + hz / 700.0)


def _mel_to_hz(mel: Tensor) -> Tensor:
    return 700.0 * (10.0 ** (mel / 2595.0) - 1.0)


@lru_cache(maxsize=4)
def _mfcc_matrices(nfft: int, nfilt: int, numcep: int, ceplifter: int) -> tuple[Tensor, Tensor]:
    """Triangular mel filterbank (nfilt, nfft//2+1) and lifted orthonormal DCT-II (nfilt, numcep).

    Same construction as python_speech_features: filter edges at FFT bins
    ``floor((nfft + 1) * hz / rate)`` of mel-spaced points from 0 Hz to Nyquist.
    """
    mels = torch.linspace(0.0, float(_hz_to_mel(torch.tensor(SAMPLE_RATE / 2.0))), nfilt + 2,
                          dtype=torch.float64)
    bins = torch.floor((nfft + 1) * _mel_to_hz(mels) / SAMPLE_RATE)
    freq = torch.arange(nfft // 2 + 1, dtype=torch.float64).view(1, -1)
    left, centre, right = bins[:-2].view(-1, 1), bins[1:-1].view(-1, 1), bins[2:].view(-1, 1)
    rising = (freq - left) / (centre - left)
    falling = (right - freq) / (right - centre)
    fbank = torch.where((freq >= left) & (freq < centre), rising, torch.zeros(()))
    fbank = torch.where((freq >= centre) & (freq < right), falling, fbank)

    n = torch.arange(nfilt, dtype=torch.float64).view(-1, 1)
    k = torch.arange(numcep, dtype=torch.float64).view(1, -1)
    dct = torch.cos(math.pi * k * (2 * n + 1) / (2 * nfilt)) * math.sqrt(2.0 / nfilt)
    dct[:, 0] /= math.sqrt(2.0)
    lifter = 1 + (ceplifter / 2.0) * torch.sin(math.pi * k / ceplifter)
    return fbank, dct * lifter


def mfcc(
    audio: Tensor, n_video_frames: int | None = None, causal: bool = False,
    state: StepState | None = None, state_key: str = "mfcc",
) -> Tensor:
    """TalkNet's input features: 13 MFCCs at 100 Hz from 16 kHz float audio (B, S) in [-1, 1].

    Identical to ``python_speech_features.mfcc(int16_audio, 16000, numcep=13)`` (25 ms
    rectangular windows every 10 ms, preemphasis 0.97, 26 filters, nfft 512, lifter 22,
    log energy as c0), computed on ``audio * 32768`` in float64 and returned as float32
    (B, 4T, 13). ``T`` is ``n_video_frames`` or ``S // 640``; the 4T-th frame that the
    framing leaves out (N s give 100N - 1 frames) repeats the last one, which is causal,
    where TalkNet's training loader wraps around to the first frame.

    ``causal=True`` delays the audio by 15 ms (240 zero samples in front), so MFCC frame j
    ends exactly at sample 160·(j + 1) and no feature of video frame t reads audio of
    frame t + 1 (the plain framing's last window of each frame reaches 15 ms ahead). In a
    stream (``state``, see :mod:`.streaming`; the entry ``state_key``) those 240 samples,
    and the one before them for the preemphasis, are the end of the previous step's audio.
    """
    frame_len, frame_step, nfft = 400, 160, 512
    if n_video_frames is None:
        n_video_frames = audio.shape[1] // SAMPLES_PER_FRAME
    x = audio.to(torch.float64) * INT16_SCALE
    if causal:
        x = with_history(state, state_key, x, dim=1, keep=frame_len - frame_step + 1, fill=0.0)
        x = x[:, 1:] - 0.97 * x[:, :-1]
    else:
        x = torch.cat([x[:, :1], x[:, 1:] - 0.97 * x[:, :-1]], dim=1)
    n_samples = x.shape[1]
    n_frames = 1 if n_samples <= frame_len else 1 + math.ceil((n_samples - frame_len) / frame_step)
    x = F.pad(x, (0, (n_frames - 1) * frame_step + frame_len - n_samples))
    frames = x.unfold(1, frame_len, frame_step)
    power = torch.fft.rfft(frames, n=nfft).abs().pow(2) / nfft
    fbank, dct = _mfcc_matrices(nfft, 26, 13, 22)
    tiny = torch.finfo(torch.float64).eps
    energy = power.sum(-1)
    energy = torch.where(energy == 0, tiny, energy)
    mel = power @ fbank.to(power.device).T
    mel = torch.where(mel == 0, tiny, mel)
    feats = torch.log(mel) @ dct.to(power.device)
    feats[..., 0] = torch.log(energy)
    target = MFCC_PER_FRAME * n_video_frames
    if feats.shape[1] < target:
        feats = torch.cat([feats, feats[:, -1:].expand(-1, target - feats.shape[1], -1)], dim=1)
    return feats[:, :target].to(torch.float32)


# ---------------------------------------------------------------------------- audio encoder


class _SqueezeExcitation(Stateful, nn.Module):
    """Channel gates from pooled features; the pool is a running mean over time when causal,
    over the last ``context_frames · rate`` frames (``rate`` frames per video frame) once
    a context limit is set."""

    def __init__(self, channels: int, reduction: int, causal: bool, rate: int) -> None:
        super().__init__()
        hidden = channels // reduction
        self.fc = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels), nn.Sigmoid()
        )
        self.causal = causal
        self.rate = rate
        self.context_frames: int | None = None

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:  # (B, C, F, T)
        if self.causal:
            window = None if self.context_frames is None else self.context_frames * self.rate
            pooled = windowed_mean(state, self.state_key, x.mean(dim=2), window)  # (B, C, T)
            gates = self.fc(pooled.transpose(1, 2)).transpose(1, 2).unsqueeze(2)
        else:
            gates = self.fc(x.mean(dim=(2, 3)))[:, :, None, None]
        return x * gates


class _SEBasicBlock(Stateful, nn.Module):
    """conv3×3 → ReLU → BN → conv3×3 → BN → SE, plus the (downsampled) residual, → ReLU."""

    def __init__(self, inplanes: int, planes: int, stride: int, reduction: int, causal: bool, rate: int) -> None:
        super().__init__()
        self.conv1 = CausalConv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False,
                                  causal=causal)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = CausalConv2d(planes, planes, 3, padding=1, bias=False, causal=causal)
        self.bn2 = nn.BatchNorm2d(planes)
        self.se = _SqueezeExcitation(planes, reduction, causal, rate)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            # A 1×1 convolution looks at one frame only, so it is causal as it is.
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        out = self.bn1(F.relu(run_layer(self.conv1, x, state)))
        out = run_layer(self.se, self.bn2(run_layer(self.conv2, out, state)), state)
        residual = x if self.downsample is None else self.downsample(x)
        return F.relu(out + residual)


class _AudioEncoder(Stateful, nn.Module):
    """SE-ResNet over the (13 × 4T) MFCC image; mean over frequency → (B, T, C) at 25 Hz."""

    def __init__(self, config: TalkNetConfig, causal: bool) -> None:
        super().__init__()
        channels = config.audio_channels
        self.conv1 = CausalConv2d(1, channels[0], 7, stride=(2, 1), padding=3, bias=False,
                                  causal=causal)
        self.bn1 = nn.BatchNorm2d(channels[0])
        strides = (1, 2, 2, 1)
        inplanes = channels[0]
        rate = MFCC_PER_FRAME  # time steps per video frame, halved by each strided layer
        for index, (blocks, planes, stride) in enumerate(zip(config.audio_blocks, channels, strides)):
            rate //= stride
            layer = [_SEBasicBlock(inplanes, planes, stride, config.se_reduction, causal, rate)]
            layer += [_SEBasicBlock(planes, planes, 1, config.se_reduction, causal, rate)
                      for _ in range(blocks - 1)]
            self.add_module(f"layer{index + 1}", nn.Sequential(*layer))
            inplanes = planes

    def forward(self, mfcc: Tensor, state: StepState | None = None) -> Tensor:  # (B, 4T, 13)
        x = mfcc.unsqueeze(1).transpose(2, 3)  # (B, 1, 13, 4T): time is the last axis
        x = F.relu(self.bn1(run_layer(self.conv1, x, state)))
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = run_layers(layer, x, state)
        return x.mean(dim=2).transpose(1, 2)


# ---------------------------------------------------------------------------- visual encoder


def _visual_bn2d(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, momentum=0.01, eps=0.001)


class _ResNetLayer(nn.Module):
    """Two residual units of the lip-reading ResNet-18 (``*a`` and ``*b`` keys).

    Unit a: conv-BN-ReLU-conv + residual (1×1 conv when strided), then BN-ReLU. Unit b:
    the same convs, with the pre-BN sum of unit a as its residual (as the official code).
    """

    def __init__(self, inplanes: int, planes: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        self.conv1a = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1a = _visual_bn2d(planes)
        self.conv2a = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.downsample = nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False)
        self.outbna = _visual_bn2d(planes)
        self.conv1b = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn1b = _visual_bn2d(planes)
        self.conv2b = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.outbnb = _visual_bn2d(planes)

    def forward(self, x: Tensor) -> Tensor:
        residual = x if self.stride == 1 else self.downsample(x)
        unit_a = self.conv2a(F.relu(self.bn1a(self.conv1a(x)))) + residual
        out = F.relu(self.outbna(unit_a))
        out = self.conv2b(F.relu(self.bn1b(self.conv1b(out)))) + unit_a
        return F.relu(self.outbnb(out))


class _VisualResNet(nn.Module):
    def __init__(self, channels: tuple[int, int, int, int]) -> None:
        super().__init__()
        inplanes = channels[0]
        for index, (planes, stride) in enumerate(zip(channels, (1, 2, 2, 2))):
            self.add_module(f"layer{index + 1}", _ResNetLayer(inplanes, planes, stride))
            inplanes = planes
        self.avgpool = nn.AvgPool2d(4, stride=1)

    def forward(self, x: Tensor) -> Tensor:  # (N, C, 28, 28) -> (N, C')
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.avgpool(x).flatten(1)


class _VisualFrontend(Stateful, nn.Module):
    """3D conv stem over (time, H, W) per sample, then a 2D ResNet-18 per frame."""

    def __init__(self, channels: tuple[int, int, int, int], causal: bool) -> None:
        super().__init__()
        self.frontend3D = nn.Sequential(
            CausalConv3d(1, channels[0], (5, 7, 7), stride=(1, 2, 2), padding=(2, 3, 3),
                         bias=False, causal=causal),
            nn.BatchNorm3d(channels[0], momentum=0.01, eps=0.001),
            nn.ReLU(),
            ChannelsLastMaxPool3d((1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1)),
        )
        self.resnet = _VisualResNet(channels)

    def forward(self, faces: Tensor, state: StepState | None = None) -> Tensor:  # (B, 1, T, H, W) normalised
        batch, frames = faces.shape[0], faces.shape[2]
        x = run_layers(self.frontend3D, faces, state).transpose(1, 2)  # (B, T, C, H', W')
        x = self.resnet(x.reshape(batch * frames, *x.shape[2:]))
        return x.view(batch, frames, -1)


class _DSConv1d(Stateful, nn.Module):
    """Residual depthwise-separable block: ReLU, BN, depthwise k3, PReLU, gLN, pointwise."""

    def __init__(self, channels: int, causal: bool) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.ReLU(),
            nn.BatchNorm1d(channels),
            CausalConv1d(channels, channels, 3, padding=1, groups=channels, bias=False,
                         causal=causal),
            nn.PReLU(),
            GlobalLayerNorm(channels, eps=1e-8, causal=causal),
            nn.Conv1d(channels, channels, 1, bias=False),
        )

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        return run_layers(self.net, x, state) + x


class _VisualTCN(Stateful, nn.Module):
    def __init__(self, channels: int, blocks: int, causal: bool) -> None:
        super().__init__()
        self.net = nn.Sequential(*[_DSConv1d(channels, causal) for _ in range(blocks)])

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        return run_layers(self.net, x, state)


class _VisualConv1D(Stateful, nn.Module):
    def __init__(self, channels: int, hidden: int, out: int, causal: bool) -> None:
        super().__init__()
        self.net = nn.Sequential(
            CausalConv1d(channels, hidden, 5, padding=2, causal=causal),
            nn.BatchNorm1d(hidden),
            nn.ReLU(),
            nn.Conv1d(hidden, out, 1),
        )

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        return run_layers(self.net, x, state)


# ---------------------------------------------------------------------------- fusion


class _AttentionLayer(Stateful, nn.Module):
    """Post-LN transformer layer: queries from ``tar``, keys/values and residual from ``src``."""

    def __init__(self, dim: int, heads: int, dropout: float, causal: bool) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout)
        self.linear1 = nn.Linear(dim, dim * 4)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim * 4, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.causal = causal
        self.context_frames: int | None = None

    def forward(self, src: Tensor, tar: Tensor, state: StepState | None = None) -> Tensor:  # (B, T, C) each
        if self.causal:
            attended = multihead_attention(self.self_attn, tar, src, self.context_frames, state, self.state_key)
        else:
            src_t, tar_t = src.transpose(0, 1), tar.transpose(0, 1)
            attended = self.self_attn(tar_t, src_t, src_t, need_weights=False)[0].transpose(0, 1)
        src = self.norm1(src + self.dropout1(attended))
        ffn = self.linear2(self.dropout(F.relu(self.linear1(src))))
        return self.norm2(src + self.dropout2(ffn))


class _TalkNetModel(nn.Module):
    """The ``model.*`` part of the checkpoint: encoders and cross/self attention."""

    def __init__(self, config: TalkNetConfig, causal: bool) -> None:
        super().__init__()
        d = config.stream_dim
        visual = config.visual_channels[-1]
        self.visualFrontend = _VisualFrontend(config.visual_channels, causal)
        self.visualTCN = _VisualTCN(visual, config.tcn_blocks, causal)
        self.visualConv1D = _VisualConv1D(visual, config.visual_hidden, d, causal)
        self.audioEncoder = _AudioEncoder(config, causal)
        self.crossA2V = _AttentionLayer(d, config.heads, config.dropout, causal)
        self.crossV2A = _AttentionLayer(d, config.heads, config.dropout, causal)
        self.selfAV = _AttentionLayer(2 * d, config.heads, config.dropout, causal)

    def visual_frames(self, faces: Tensor, state: StepState | None = None) -> Tensor:
        """(B, T, H, W) in 0–255 → per-frame features (B, T, C) of the 3D stem + ResNet-18."""
        return run_layer(self.visualFrontend, ((faces / 255.0 - FACE_MEAN) / FACE_STD).unsqueeze(1), state)

    def forward(self, mfcc: Tensor, faces: Tensor, state: StepState | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Fused (B, T, 2d), and the cross-attended audio and visual streams (B, T, d)."""
        return self.fuse(mfcc, self.visual_frames(faces, state), state)

    def fuse(self, mfcc: Tensor | None, visual_frames: Tensor, state: StepState | None = None,
             audio: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`forward` from the output of :meth:`visual_frames` (the cacheable frontend);
        ``audio``: the audio encoder's output of ``mfcc``, when already computed."""
        if audio is None:
            audio = run_layer(self.audioEncoder, mfcc, state)
        visual = run_layer(self.visualTCN, visual_frames.transpose(1, 2), state)
        visual = run_layer(self.visualConv1D, visual, state).transpose(1, 2)
        audio_c = self.crossA2V(src=audio, tar=visual, state=state)
        visual_c = self.crossV2A(src=visual, tar=audio, state=state)
        both = torch.cat([audio_c, visual_c], dim=2)
        return self.selfAV(src=both, tar=both, state=state), audio_c, visual_c


class _Head(nn.Module):
    """``lossAV``/``lossA``/``lossV``: one Linear to the two ASD classes."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.FC = nn.Linear(dim, 2)

    def forward(self, x: Tensor) -> Tensor:
        return self.FC(x)


# ---------------------------------------------------------------------------- backbone


class TalkNet(Backbone):
    """TalkNet-ASD backbone: (MFCC (B, 4T, 13), faces (B, T, 112, 112)) → (B, T, 256).

    ``batchnorm`` (see :class:`Backbone`): "frozen" (default) keeps the BatchNorms in eval
    mode while training, so the batch mixes neither samples nor future frames; "batch"
    trains them the usual way, for a network trained from scratch.
    """

    lora_targets = (r"model\.(crossA2V|crossV2A|selfAV)\.self_attn",)
    lora_r = 16
    lora_alpha = 16
    streams = True
    # The visual frontend is ~94 % of the backbone's cost (full size, CPU); the audio encoder
    # (~2 %) stays in the trunk: its squeeze-excitation statistics span the context.
    frontend_inputs = ("faces",)
    frontend_lead_frames = 4  # the 3D stem's 5-frame temporal kernel
    frontend_modules = ("model.visualFrontend",)

    def __init__(
        self,
        config: TalkNetConfig | None = None,
        causal: bool = True,
        batchnorm: str = "frozen",
    ) -> None:
        super().__init__()
        self.config = config or TalkNetConfig()
        self.dim = self.config.dim
        self.model = _TalkNetModel(self.config, causal)
        self.lossAV = _Head(self.config.dim)
        self.lossA = _Head(self.config.stream_dim)
        self.lossV = _Head(self.config.stream_dim)
        self.set_causal(causal)
        self.set_batchnorm(batchnorm)

    @classmethod
    def tiny(cls, causal: bool = True) -> TalkNet:
        """A tiny random TalkNet for tests (see :meth:`TalkNetConfig.tiny`)."""
        return cls(TalkNetConfig.tiny(), causal=causal)

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike, causal: bool = False, config: TalkNetConfig | None = None
    ) -> TalkNet:
        """Load an official ``pretrain_TalkSet.model``/``pretrain_AVA.model`` strictly.

        Raises :class:`~vapmodel.backbones.checkpoints.CheckpointError` listing missing, unexpected and mis-shaped
        keys. ``causal`` only changes the computation, not the weights.
        """
        state = load_checkpoint(path)
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: expected a state dict, got {type(state).__name__}")
        network = cls(config, causal=causal)
        network.load_official_state_dict(state, source=str(path))
        return network.eval()

    def load_official_state_dict(self, state: dict[str, Tensor], source: str = "checkpoint") -> None:
        """Load a flat official state dict (optional ``module.`` prefix) or fail with a list."""
        state = {key.removeprefix("module."): value for key, value in state.items()}
        load_state_dict_strict(self, state, source=f"{source} (expected an official TalkNet state dict)")

    # ------------------------------------------------------------------ modes

    def set_causal(self, causal: bool) -> None:
        """Switch between the official (non-causal) and the causal computation."""
        set_causal(self, causal)
        self.causal = causal

    # ------------------------------------------------------------------ computation

    mfcc = staticmethod(mfcc)

    def trunk_features(self, audio: Tensor, n_frames: int, state: StepState | None = None) -> dict[str, Tensor]:
        """MFCCs (B, 4T, 13) of the 16 kHz audio (B, 640·T)."""
        return {"mfcc": mfcc(audio, n_frames, self.causal, state, f"{self.state_key}.mfcc")}

    def frontend_features(self, faces: Tensor) -> dict[str, Tensor]:
        """The faces (B, T, 112, 112) in 0–255 as they are."""
        return {"faces": faces}

    def encode(self, mfcc: Tensor, faces: Tensor, state: StepState | None = None) -> Tensor:
        """Fused audio-visual embedding (B, T, 256) from MFCC (B, 4T, 13) and faces (B, T, H, W)."""
        _check_lengths(mfcc, faces)
        return self.model(mfcc, faces, state)[0]

    def frontend(self, faces: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        """The pretrained per-frame visual frontend: ``visual`` (B, T, C)."""
        return {"visual": self.model.visual_frames(faces, state)}

    def trunk(self, mfcc: Tensor | None = None, visual: Tensor | None = None, state: StepState | None = None,
              audio_frames: Tensor | None = None) -> Tensor:
        """:meth:`encode` from the MFCCs and the :meth:`frontend` output; ``audio_frames``
        (B, T, C) instead of the MFCCs: the audio encoder's output, computed elsewhere (an
        exported engine, see :mod:`vapmodel.engine`)."""
        if audio_frames is None:
            _check_lengths(mfcc, visual.unsqueeze(-1))
        return self.model.fuse(mfcc, visual, state, audio_frames)[0]

    def forward(self, audio_or_mfcc: Tensor, faces: Tensor, state: StepState | None = None) -> Tensor:
        """``(mfcc (B, 4T, 13), faces)`` or, as every Backbone, ``(audio (B, S), faces)``."""
        if audio_or_mfcc.dim() == 2:
            return super().forward(audio_or_mfcc, faces, state)
        return self.encode(audio_or_mfcc, faces, state)

    def conv_batchnorm_pairs(self) -> Iterator[tuple[str, str]]:
        """The stem, the ResNet-18's and the audio encoder's convolutions with a BatchNorm right after them."""
        yield "model.visualFrontend.frontend3D.0", "model.visualFrontend.frontend3D.1"
        yield "model.visualConv1D.net.0", "model.visualConv1D.net.1"
        yield "model.audioEncoder.conv1", "model.audioEncoder.bn1"
        for name, module in self.named_modules():
            if isinstance(module, _ResNetLayer):
                yield f"{name}.conv1a", f"{name}.bn1a"
                yield f"{name}.conv1b", f"{name}.bn1b"
            elif isinstance(module, _SEBasicBlock):
                yield f"{name}.conv2", f"{name}.bn2"
                if module.downsample is not None:
                    yield f"{name}.downsample.0", f"{name}.downsample.1"

    def asd_logits(self, mfcc: Tensor, faces: Tensor) -> Tensor:
        """Active-speaker logits (B, T, 2) from the ``lossAV`` head (class 1 = speaking)."""
        return self.lossAV(self.encode(mfcc, faces))


def _check_lengths(mfcc: Tensor, faces: Tensor) -> None:
    if mfcc.dim() != 3 or faces.dim() != 4:
        raise ValueError(f"expected mfcc (B, 4T, 13) and faces (B, T, H, W), got "
                         f"{tuple(mfcc.shape)} and {tuple(faces.shape)}")
    if mfcc.shape[1] != MFCC_PER_FRAME * faces.shape[1]:
        raise ValueError(f"mfcc has {mfcc.shape[1]} frames, expected 4 × {faces.shape[1]} face frames")
