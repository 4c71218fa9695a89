"""AV-HuBERT's visual encoder in plain PyTorch, keyed like fairseq's ``AVHubertModel``.

Video-only path of AV-HuBERT (what Whisper-Flamingo uses): a 3D-conv + ResNet-18 lip
frontend gives 512 features per frame, ``feature_extractor_video.proj`` maps them to D,
the (absent) audio features are zeros, ``concat(audio, video)`` is layer-normed and
projected back to D (``post_extract_proj``), then a wav2vec2-style pre-LN transformer with
a weight-normed convolutional position embedding gives (B, T, D) at 25 Hz. Parameter
names are fairseq's, so ``state["model"]`` of an official checkpoint (pre-trained,
``encoder.w2v_model.``-prefixed fine-tuned, or inside a Whisper-Flamingo checkpoint)
loads strictly. Attention calls its ``q_proj``/``k_proj``/``v_proj``/``out_proj`` Linear
layers (fairseq's fast path reads their weights directly, which would bypass LoRA).
Dropouts are left out: the encoder is used frozen, adapted through LoRA.

Causal mode (``causal=True``): the frontend's temporal convolution (kernel 5) is padded
on the left only (its trained, centred kernel then lags by 2 frames), the convolutional
position embedding keeps only its taps at offsets <= 0 (the kernel is centred, so the
past taps keep their trained relative positions), self-attention is masked (to the last
``context_frames`` frames once MM-VAP sets a context limit), and batch-norm always uses
its running statistics (batch statistics would mix frames across time and samples; see
``frozen_batchnorm``). Every causal layer also runs incrementally, its
stream state passed in explicitly (see :mod:`.streaming`).

Input: 88x88 grayscale mouth crops, see :func:`mouth_rois` for how they are cut from the
toolkit's face crops.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.faces.crop import DEFAULT_CROP, MOUTH_SIZE, mouth_roi, mouth_square
from vapmodel.backbones.base import keep_batchnorm_frozen
from vapmodel.backbones.causal import CausalConv3d
from vapmodel.backbones.checkpoints import (
    CheckpointError,
    load_checkpoint,
    load_state_dict_strict,
    state_dict_of,
    sub_state_dict,
)
from vapmodel.backbones.speed import ChannelsLastMaxPool3d
from vapmodel.backbones.streaming import (
    Stateful,
    StepState,
    cached_attention,
    run_layer,
    run_layers,
    with_history,
)

# AV-HuBERT's input normalisation, after scaling pixels to [0, 1].
MOUTH_MEAN = 0.421
MOUTH_STD = 0.165
# Mouth region in a face crop: centre row, centre column, side, as fractions (see mouth_rois),
# in the crops of the build's default preset.
MOUTH_ROI = mouth_roi(DEFAULT_CROP)
# Keys of official checkpoints that the video-only encoder does not use.
UNUSED_KEYS = ("feature_extractor_audio.", "mask_emb", "final_proj.", "label_embs_concat")

__all__ = [
    "AVHUBERT_SIZES",
    "AVHubertDims",
    "AVHubertVisualEncoder",
    "MOUTH_ROI",
    "avhubert_dims_from_weights",
    "avhubert_weights",
    "load_avhubert",
    "mouth_rois",
]


@dataclass(frozen=True)
class AVHubertDims:
    """Transformer and frontend sizes (fairseq's ``encoder_*`` and ``conv_pos*`` fields)."""

    width: int = 1024
    layers: int = 24
    heads: int = 16
    ffn: int = 4096
    conv_pos: int = 128
    conv_pos_groups: int = 16
    resnet_channels: int = 64  # ResNet-18 stem width; the trunk doubles it three times


AVHUBERT_SIZES: dict[str, AVHubertDims] = {
    "base": AVHubertDims(width=768, layers=12, heads=12, ffn=3072),
    "large": AVHubertDims(),
}


def mouth_rois(faces: Tensor, roi: tuple[float, float, float] = MOUTH_ROI) -> Tensor:
    """AV-HuBERT input from face crops: (B, T, H, W) in 0-255 -> normalised (B, T, 88, 88).

    AV-HuBERT was trained on 96x96 mouth regions cut around the mouth landmarks of faces
    aligned to a mean face, and tested on their 88x88 centre. ``roi`` = (centre row, centre
    column, side) as fractions of the crop is the stand-in for that region (no landmark
    alignment); it depends on how the crops were framed: ``vapdata.faces.crop.mouth_roi(preset)``
    gives it for each crop preset of ``vapdata build`` (default: the default preset's).
    Its central 88/96 is resized to 88x88 (bilinear), scaled to [0, 1] and normalised with
    AV-HuBERT's mean 0.421 and std 0.165.
    """
    height, width = faces.shape[-2:]
    top, left, size = mouth_square(roi, height, width)
    if size < 1 or top < 0 or left < 0 or top + size > height or left + size > width:
        raise ValueError(f"mouth region {roi} does not fit in {height}x{width} face crops")
    mouths = faces[..., top:top + size, left:left + size].float()
    lead = mouths.shape[:-2]
    mouths = F.interpolate(mouths.reshape(-1, 1, size, size), size=(MOUTH_SIZE, MOUTH_SIZE),
                           mode="bilinear", align_corners=False)
    return (mouths.reshape(*lead, MOUTH_SIZE, MOUTH_SIZE) / 255.0 - MOUTH_MEAN) / MOUTH_STD


# --- lip frontend (fairseq avhubert/resnet.py layout) --------------------------------------


class BasicBlock(nn.Module):
    """ResNet basic block with PReLU activations (``relu1``/``relu2``) and 1x1 downsample."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu1 = nn.PReLU(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.relu2 = nn.PReLU(channels)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False), nn.BatchNorm2d(channels)
            )

    def forward(self, x: Tensor) -> Tensor:
        out = self.bn2(self.conv2(self.relu1(self.bn1(self.conv1(x)))))
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu2(out + residual)


class ResNetTrunk(nn.Module):
    """ResNet-18 trunk (four layers of two blocks) + global average pool, per image."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        widths = [channels * 2**i for i in range(4)]
        in_channels = channels
        for index, width in enumerate(widths):
            stride = 1 if index == 0 else 2
            layer = nn.Sequential(BasicBlock(in_channels, width, stride), BasicBlock(width, width))
            self.add_module(f"layer{index + 1}", layer)
            in_channels = width
        self.out_channels = in_channels

    def forward(self, x: Tensor) -> Tensor:
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
        return x.mean(dim=(2, 3))


class LipFrontend(Stateful, nn.Module):
    """Mouth crops (B, T, 88, 88) -> (B, T, 512): 3D conv stem over time, then a 2D ResNet."""

    def __init__(self, channels: int, causal: bool) -> None:
        super().__init__()
        self.frontend3D = nn.Sequential(
            CausalConv3d(1, channels, (5, 7, 7), stride=(1, 2, 2), padding=(2, 3, 3), bias=False, causal=causal),
            nn.BatchNorm3d(channels),
            nn.PReLU(channels),
            ChannelsLastMaxPool3d((1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1)),
        )
        self.trunk = ResNetTrunk(channels)

    def forward(self, mouths: Tensor, state: StepState | None = None) -> Tensor:
        batch, frames = mouths.shape[:2]
        x = run_layers(self.frontend3D, mouths.unsqueeze(1), state)  # (B, C, T, H, W)
        x = x.transpose(1, 2).flatten(0, 1)  # (B*T, C, H, W): the trunk is per frame
        return self.trunk(x).view(batch, frames, -1)


class VideoFeatureExtractor(Stateful, nn.Module):
    """fairseq's ``SubModel`` for video: ``resnet`` then ``proj`` (512 -> D)."""

    def __init__(self, dims: AVHubertDims, causal: bool) -> None:
        super().__init__()
        self.resnet = LipFrontend(dims.resnet_channels, causal)
        self.proj = nn.Linear(self.resnet.trunk.out_channels, dims.width)

    def forward(self, mouths: Tensor, state: StepState | None = None) -> Tensor:
        return self.proj(run_layer(self.resnet, mouths, state))


# --- transformer (fairseq wav2vec2 TransformerEncoder layout) --------------------------------


class ConvPositionalEmbedding(Stateful, nn.Module):
    """Grouped Conv1d (even kernel, "same" length) with weight norm over dim 2, keyed
    ``weight_g``/``weight_v``/``bias`` like ``nn.utils.weight_norm``.

    Causal: only the taps at offsets <= 0 (the first ``kernel // 2 + 1``) are applied.
    """

    def __init__(self, width: int, kernel: int, groups: int, causal: bool) -> None:
        super().__init__()
        self.causal = causal
        self.groups = groups
        self.weight_g = nn.Parameter(torch.ones(1, 1, kernel))
        self.weight_v = nn.Parameter(torch.randn(width, width // groups, kernel) * (4 / (kernel * width)) ** 0.5)
        self.bias = nn.Parameter(torch.zeros(width))

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:  # x: (B, D, T)
        weight = self.weight_v * (self.weight_g / self.weight_v.norm(dim=(0, 1), keepdim=True))
        half = weight.shape[-1] // 2
        if self.causal:
            past = with_history(state, self.state_key, x, dim=-1, keep=half, fill=0.0)
            return F.conv1d(past, weight[..., : half + 1], self.bias, groups=self.groups)
        out = F.conv1d(x, weight, self.bias, padding=half, groups=self.groups)
        return out[..., : x.shape[-1]]  # an even kernel gives one frame too many


class SelfAttention(Stateful, nn.Module):
    """fairseq ``MultiheadAttention`` (self-attention) through its four Linear layers."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(width, width)
        self.k_proj = nn.Linear(width, width)
        self.v_proj = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: Tensor, causal: bool = False, window: int | None = None,
                state: StepState | None = None) -> Tensor:
        """Full attention, or causal attention to the last ``window`` frames (None: all;
        streaming, over the cached keys and values of the earlier frames too)."""
        def heads(projected: Tensor) -> Tensor:
            return projected.view(*x.shape[:2], self.heads, -1).transpose(1, 2)

        q, k, v = heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        if causal:
            attended = cached_attention(state, self.state_key, q, k, v, window)
        else:
            attended = F.scaled_dot_product_attention(q, k, v)
        return self.out_proj(attended.transpose(1, 2).flatten(2))


class EncoderLayer(nn.Module):
    """wav2vec2 ``TransformerSentenceEncoderLayer`` with ``layer_norm_first=True``."""

    def __init__(self, dims: AVHubertDims) -> None:
        super().__init__()
        self.self_attn = SelfAttention(dims.width, dims.heads)
        self.self_attn_layer_norm = nn.LayerNorm(dims.width)
        self.fc1 = nn.Linear(dims.width, dims.ffn)
        self.fc2 = nn.Linear(dims.ffn, dims.width)
        self.final_layer_norm = nn.LayerNorm(dims.width)

    def forward(self, x: Tensor, causal: bool = False, window: int | None = None,
                state: StepState | None = None) -> Tensor:
        x = x + self.self_attn(self.self_attn_layer_norm(x), causal, window, state)
        return x + self.fc2(F.gelu(self.fc1(self.final_layer_norm(x))))


class TransformerEncoder(Stateful, nn.Module):
    """Position convolution (+ GELU, residual), pre-LN layers, final layer norm."""

    def __init__(self, dims: AVHubertDims, causal: bool) -> None:
        super().__init__()
        self.causal = causal
        self.context_frames: int | None = None
        self.pos_conv = nn.Sequential(
            ConvPositionalEmbedding(dims.width, dims.conv_pos, dims.conv_pos_groups, causal), nn.GELU()
        )
        self.layers = nn.ModuleList(EncoderLayer(dims) for _ in range(dims.layers))
        self.layer_norm = nn.LayerNorm(dims.width)

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:  # x: (B, T, D)
        x = x + run_layers(self.pos_conv, x.transpose(1, 2), state).transpose(1, 2)
        for layer in self.layers:
            x = layer(x, self.causal, self.context_frames, state)
        return self.layer_norm(x)


class AVHubertVisualEncoder(Stateful, nn.Module):
    """Normalised mouth crops (B, T, 88, 88) -> AV-HuBERT features (B, T, D) at 25 Hz.

    ``frozen_batchnorm`` keeps the frontend's batch norms in eval mode (running
    statistics) even while training; causal mode needs it. Turn it off only to fine-tune
    the frontend non-causally.
    """

    def __init__(self, dims: AVHubertDims, causal: bool = False, frozen_batchnorm: bool = True) -> None:
        super().__init__()
        if causal and not frozen_batchnorm:
            raise ValueError("causal mode needs frozen batch norms: batch statistics see the future")
        self.dims = dims
        self.frozen_batchnorm = frozen_batchnorm
        self.feature_extractor_video = VideoFeatureExtractor(dims, causal)
        self.layer_norm = nn.LayerNorm(2 * dims.width)  # over concat(audio, video)
        self.post_extract_proj = nn.Linear(2 * dims.width, dims.width)
        self.encoder = TransformerEncoder(dims, causal)

    def train(self, mode: bool = True) -> AVHubertVisualEncoder:
        super().train(mode)
        if self.frozen_batchnorm:
            keep_batchnorm_frozen(self)
        return self

    def forward(self, mouths: Tensor, state: StepState | None = None) -> Tensor:
        return self.encode_frames(run_layer(self.feature_extractor_video, mouths, state), state)

    def encode_frames(self, video: Tensor, state: StepState | None = None) -> Tensor:
        """:meth:`forward` from the per-frame ``feature_extractor_video`` output (the cacheable frontend)."""
        features = torch.cat([torch.zeros_like(video), video], dim=-1)  # no audio input
        return run_layer(self.encoder, self.post_extract_proj(self.layer_norm(features)), state)


# --- loading -----------------------------------------------------------------------------


def avhubert_weights(checkpoint: Mapping) -> dict[str, Tensor]:
    """The ``AVHubertModel`` weights in a fairseq or Whisper-Flamingo checkpoint, unprefixed.

    Handles ``model`` (fairseq, pre-trained or ``encoder.w2v_model.``-prefixed fine-tuned),
    ``state_dict`` (Lightning, ``model.encoder.video_model[.w2v_model].``) and a bare
    state dict; the prefix is found from the frontend's first convolution.
    """
    state = state_dict_of(checkpoint, containers=("model", "state_dict"))
    anchor = "feature_extractor_video.resnet.frontend3D.0.weight"
    prefixes = [key[: -len(anchor)] for key in state if key.endswith(anchor)]
    if len(prefixes) != 1:
        raise CheckpointError(f"expected one AV-HuBERT video frontend in the checkpoint, found {len(prefixes)}")
    return sub_state_dict(state, prefixes[0])


def avhubert_dims_from_weights(state: Mapping[str, Tensor]) -> AVHubertDims:
    """Sizes read off AV-HuBERT weights (heads are 64-dimensional in Base and Large)."""
    width = state["feature_extractor_video.proj.weight"].shape[0]
    conv = state["encoder.pos_conv.0.weight_v"]
    layers = len({key.split(".")[2] for key in state if key.startswith("encoder.layers.")})
    return AVHubertDims(
        width=width,
        layers=layers,
        heads=max(width // 64, 1),
        ffn=state["encoder.layers.0.fc1.weight"].shape[0],
        conv_pos=conv.shape[2],
        conv_pos_groups=width // conv.shape[1],
        resnet_channels=state["feature_extractor_video.resnet.frontend3D.0.weight"].shape[0],
    )


def load_avhubert(
    path: str | Path, causal: bool = False, heads: int | None = None
) -> AVHubertVisualEncoder:
    """AV-HuBERT visual encoder from a fairseq or Whisper-Flamingo checkpoint, loaded strictly.

    Read without fairseq (restricted unpickling: config objects are skipped). Sizes come
    from the weights; ``heads`` overrides the 64-dimensions-per-head rule. Audio-frontend
    and pre-training-head keys are ignored; anything else that does not fit raises.
    """
    weights = avhubert_weights(load_checkpoint(path))
    dims = avhubert_dims_from_weights(weights)
    if heads is not None:
        dims = replace(dims, heads=heads)
    encoder = AVHubertVisualEncoder(dims, causal=causal)
    load_state_dict_strict(encoder, weights, source=str(path), ignore=UNUSED_KEYS)
    return encoder
