"""Whisper-Flamingo backbone: Whisper audio + AV-HuBERT lips, fused by tanh-gated cross-attention.

Per speaker: the Whisper encoder turns the log-mel of the speaker's audio into 50 Hz
frames; AV-HuBERT turns the mouth crops into 25 Hz frames, which Whisper-Flamingo's
``video_projection`` (Linear D_video -> width, times a learnt scalar) brings to Whisper's
width. A few Flamingo blocks let the audio frames attend to the video frames (queries =
audio), each adding ``tanh(gate) * cross-attention`` and ``tanh(gate) * feed-forward`` with
gates initialised to 0, so training starts from the pretrained audio features. Pairs of
50 Hz frames (the two that make up one video frame) are averaged to 25 Hz and projected
to 256.

Weights: the Whisper encoder from openai-whisper, Hugging Face or Whisper-Flamingo files;
AV-HuBERT from fairseq or Whisper-Flamingo files; the projection and the fusion blocks
from a Whisper-Flamingo checkpoint, whose decoder blocks hold the gated layers
(``decoder.blocks.i.gated_x_attn`` ...) with the same shapes as ours: block i takes the
weights of decoder block i. There they were trained with text queries, here the queries
are audio frames: a starting point, not a trained fusion.

Causal mode: every part is causal (see whisper.py and avhubert.py); audio frame i attends
only to video frames <= i // 2, i.e. up to the video frame it belongs to, and to the last
``context_frames`` of them once MM-VAP sets a context limit. Every part runs incrementally
too, its stream state passed in explicitly (see :mod:`.streaming`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor, nn

from vapdata.constants import SAMPLES_PER_FRAME
from vapdata.faces.crop import DEFAULT_CROP, mouth_roi
from vapmodel.backbones.avhubert import (
    AVHUBERT_SIZES,
    MOUTH_ROI,
    UNUSED_KEYS,
    AVHubertDims,
    AVHubertVisualEncoder,
    avhubert_dims_from_weights,
    avhubert_weights,
    mouth_rois,
)
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.checkpoints import load_checkpoint, load_state_dict_strict
from vapmodel.backbones.streaming import Stateful, StepState, run_layer
from vapmodel.backbones.whisper import (
    TOKENS_PER_VIDEO_FRAME,
    WHISPER_SIZES,
    MultiHeadAttention,
    WhisperDims,
    WhisperEncoder,
    WhisperLogMel,
    load_whisper_encoder,
    whisper_encoder_from_checkpoint,
)

__all__ = [
    "GatedCrossAttentionBlock",
    "WhisperFlamingo",
    "WhisperFlamingoConfig",
    "build_whisper_flamingo",
    "flamingo_fusion_weights",
]


@dataclass(frozen=True)
class WhisperFlamingoConfig:
    """Sizes of the backbone; defaults are Whisper small + AV-HuBERT Large (the paper's)."""

    whisper: WhisperDims = WHISPER_SIZES["small"]
    avhubert: AVHubertDims = AVHUBERT_SIZES["large"]
    fusion_layers: int = 2
    dim: int = 256
    causal: bool = True
    mouth_roi: tuple[float, float, float] = MOUTH_ROI  # mouth region in the face crops (their preset's)

    @classmethod
    def from_sizes(cls, whisper: str = "small", avhubert: str = "large", **kwargs) -> WhisperFlamingoConfig:
        """Config from size names ("tiny" ... "large-v3" and "base" / "large")."""
        return cls(whisper=WHISPER_SIZES[whisper.removesuffix(".en")], avhubert=AVHUBERT_SIZES[avhubert], **kwargs)

    @classmethod
    def tiny(cls, causal: bool = True) -> WhisperFlamingoConfig:
        """A configuration that runs forward and backward on a CPU in about a second.

        Heads are 64-dimensional as in the real sizes, so its checkpoints load like theirs.
        """
        return cls(
            whisper=WhisperDims(n_mels=80, n_ctx=1500, width=128, heads=2, layers=2),
            avhubert=AVHubertDims(width=64, layers=2, heads=1, ffn=128, conv_pos=8, conv_pos_groups=4,
                                  resnet_channels=4),
            fusion_layers=1,
            dim=16,
            causal=causal,
        )


class GatedCrossAttentionBlock(Stateful, nn.Module):
    """Flamingo block of Whisper-Flamingo (its parameter names): tanh-gated cross-attention
    to the video and tanh-gated feed-forward, both residual, gates initialised to 0."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.gated_x_attn = MultiHeadAttention(width, heads)
        self.gated_x_attn_ln = nn.LayerNorm(width)
        self.attn_gate = nn.Parameter(torch.zeros(1))
        self.ff_ln = nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.ff_gate = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, video: Tensor, causal: bool = False, window: int | None = None,
                state: StepState | None = None) -> Tensor:
        """Audio frames x (B, 2T, width) attend to video (B, T, width): all of it, or (causal)
        the last ``window`` video frames up to their own."""
        h = self.gated_x_attn_ln(x)
        attended = self.gated_x_attn(h, video, causal, window, TOKENS_PER_VIDEO_FRAME, state)
        x = x + self.attn_gate.tanh() * attended
        return x + self.ff_gate.tanh() * self.ff(self.ff_ln(x))


class VideoProjection(nn.Module):
    """Whisper-Flamingo's ``video_projection`` Linear and ``video_projection_scalar``."""

    def __init__(self, video_width: int, width: int) -> None:
        super().__init__()
        self.proj = nn.Linear(video_width, width)
        self.scalar = nn.Parameter(torch.tensor(1.0))

    def forward(self, video: Tensor) -> Tensor:
        return self.scalar * self.proj(video)


class WhisperFlamingo(Backbone):
    """Per-speaker Whisper-Flamingo backbone: audio (B, 640 T), faces (B, T, 112, 112) -> (B, T, 256).

    Trainable by design beyond LoRA: :attr:`new_modules` (projection, fusion, output).
    """

    frame_hz = 25
    lora_targets = (
        r"audio\.blocks\.\d+\.attn\.(query|key|value|out)",
        r"video\.encoder\.layers\.\d+\.self_attn\.(q_proj|k_proj|v_proj|out_proj)",
    )
    lora_r = 32
    lora_alpha = 64
    new_modules = ("video_projection", "fusion", "out_proj")
    streams = True
    # AV-HuBERT's lip ResNet is the cacheable frontend; Whisper's stem stays in the trunk
    # (its log-mel floor follows a running maximum).
    frontend_inputs = ("mouths",)
    frontend_lead_frames = 4  # the 3D stem's 5-frame temporal kernel
    frontend_modules = ("video.feature_extractor_video",)

    def __init__(self, config: WhisperFlamingoConfig | None = None) -> None:
        super().__init__()
        config = config or WhisperFlamingoConfig()
        self.config = config
        self.dim = config.dim
        self.causal = config.causal
        self.context_frames: int | None = None  # of the fusion's attention to the video
        width = config.whisper.width
        self.log_mel = WhisperLogMel(config.whisper.n_mels, causal=config.causal)
        self.audio = WhisperEncoder(config.whisper, causal=config.causal)
        self.video = AVHubertVisualEncoder(config.avhubert, causal=config.causal)
        self.video_projection = VideoProjection(config.avhubert.width, width)
        self.fusion = nn.ModuleList(
            GatedCrossAttentionBlock(width, config.whisper.heads) for _ in range(config.fusion_layers)
        )
        self.out_proj = nn.Linear(width, config.dim)

    def trunk_features(self, audio: Tensor, n_frames: int, state: StepState | None = None) -> dict[str, Tensor]:
        """Whisper log-mel (B, n_mels, 4 T) of the audio (B, 640·T)."""
        if audio.shape[-1] != n_frames * SAMPLES_PER_FRAME:
            raise ValueError(
                f"audio has {audio.shape[-1]} samples for {n_frames} video frames; "
                f"expected {n_frames * SAMPLES_PER_FRAME} ({SAMPLES_PER_FRAME} per frame)"
            )
        return {"mel": run_layer(self.log_mel, audio, state)}

    def frontend_features(self, faces: Tensor) -> dict[str, Tensor]:
        """Normalised mouth crops (B, T, 88, 88) of the faces."""
        return {"mouths": mouth_rois(faces, self.config.mouth_roi)}

    def encode(self, mel: Tensor, mouths: Tensor, state: StepState | None = None) -> Tensor:
        """(B, T, dim) at 25 Hz from :meth:`features`."""
        return self.trunk(mel, **self.frontend(mouths, state), state=state)

    def frontend(self, mouths: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        """The pretrained per-frame lip frontend: ``video`` (B, T, C)."""
        return {"video": run_layer(self.video.feature_extractor_video, mouths, state)}

    def trunk(self, mel: Tensor, video: Tensor, state: StepState | None = None) -> Tensor:
        """:meth:`encode` from the log-mel and the :meth:`frontend` output."""
        batch, frames = video.shape[:2]
        audio = run_layer(self.audio, mel, state)  # (B, 2T, width) at 50 Hz
        if audio.shape[1] != TOKENS_PER_VIDEO_FRAME * frames:
            raise ValueError(f"{mel.shape[-1]} mel frames do not match {frames} video frames (4 per frame)")
        video = self.video_projection(self.video.encode_frames(video, state))  # (B, T, width)
        for block in self.fusion:
            audio = block(audio, video, self.causal, self.context_frames, state)
        pooled = audio.view(batch, frames, TOKENS_PER_VIDEO_FRAME, -1).mean(dim=2)
        return self.out_proj(pooled)

    @classmethod
    def from_pretrained(
        cls,
        *,
        whisper: str | Path | None = None,
        avhubert: str | Path | None = None,
        flamingo: str | Path | None = None,
        whisper_size: str | None = None,
        fusion_layers: int = 2,
        dim: int = 256,
        causal: bool = True,
        mouth_roi: tuple[float, float, float] = MOUTH_ROI,
    ) -> WhisperFlamingo:
        """Build with official weights, every part loaded strictly.

        ``flamingo``: a Whisper-Flamingo Lightning checkpoint; gives the Whisper encoder,
        AV-HuBERT, the video projection and the first ``fusion_layers`` gated blocks
        (unless ``whisper`` / ``avhubert`` name other files for those encoders).
        ``whisper``: openai-whisper ``.pt``, Lightning ``.ckpt`` or Hugging Face folder.
        ``avhubert``: fairseq AV-HuBERT checkpoint (pre-trained or fine-tuned).
        Parts without a file keep their fresh initialisation (gates at 0).
        """
        flamingo_checkpoint = load_checkpoint(flamingo) if flamingo is not None else None
        if whisper is not None:
            audio = load_whisper_encoder(whisper, whisper_size, causal=causal)
        elif flamingo_checkpoint is not None:
            audio = whisper_encoder_from_checkpoint(flamingo_checkpoint, whisper_size, causal, str(flamingo))
        else:
            audio = WhisperEncoder(WHISPER_SIZES[whisper_size or "small"], causal=causal)
        video_source = avhubert if avhubert is not None else flamingo
        video_checkpoint = load_checkpoint(avhubert) if avhubert is not None else flamingo_checkpoint
        video_weights = avhubert_weights(video_checkpoint) if video_checkpoint is not None else None
        video_dims = avhubert_dims_from_weights(video_weights) if video_weights is not None else AVHUBERT_SIZES["large"]
        config = WhisperFlamingoConfig(
            whisper=audio.dims, avhubert=video_dims, fusion_layers=fusion_layers, dim=dim, causal=causal,
            mouth_roi=mouth_roi,
        )
        model = cls(config)
        model.audio = audio
        if video_weights is not None:
            load_state_dict_strict(model.video, video_weights, source=str(video_source), ignore=UNUSED_KEYS)
        if flamingo_checkpoint is not None:
            fused = nn.ModuleDict({"video_projection": model.video_projection, "fusion": model.fusion})
            weights = flamingo_fusion_weights(flamingo_checkpoint["state_dict"], fusion_layers)
            load_state_dict_strict(fused, weights, source=f"{flamingo} (projection and gated layers)")
        return model


def flamingo_fusion_weights(state: Mapping[str, Tensor], fusion_layers: int) -> dict[str, Tensor]:
    """Our ``video_projection.*`` and ``fusion.i.*`` weights from a Whisper-Flamingo state dict.

    Block i comes from ``model.decoder.blocks.i`` (its gated cross-attention, layer norms,
    feed-forward and gates); missing blocks or keys surface as missing keys when loaded.
    """
    weights = {
        "video_projection.scalar": state.get("model.encoder.video_projection_scalar"),
        "video_projection.proj.weight": state.get("model.encoder.video_projection.weight"),
        "video_projection.proj.bias": state.get("model.encoder.video_projection.bias"),
    }
    gated = ("gated_x_attn.", "gated_x_attn_ln.", "attn_gate", "ff_ln.", "ff.", "ff_gate")
    for index in range(fusion_layers):
        prefix = f"model.decoder.blocks.{index}."
        for key, value in state.items():
            if key.startswith(prefix) and key[len(prefix):].startswith(gated):
                weights[f"fusion.{index}.{key[len(prefix):]}"] = value
    return {key: value for key, value in weights.items() if value is not None}


def build_whisper_flamingo(
    size: str = "base",
    causal: bool = True,
    whisper_size: str | None = None,
    avhubert_size: str = "large",
    fusion_layers: int = 2,
    dim: int = 256,
    whisper_checkpoint: str | None = None,
    avhubert_checkpoint: str | None = None,
    flamingo_checkpoint: str | None = None,
    crop: str = DEFAULT_CROP,
) -> WhisperFlamingo:
    """The backbone from config options (``backbone.options`` of a run config).

    ``size="tiny"``: the random test-sized network. Otherwise Whisper ``whisper_size``
    (default "small") + AV-HuBERT ``avhubert_size``; with checkpoints (see
    :meth:`WhisperFlamingo.from_pretrained`) the sizes come from the files and
    ``whisper_size``, if given, is checked against them. ``crop``: the crop preset the
    shards were built with (``vapdata build --crop``), which places the mouth region.
    """
    roi = mouth_roi(crop)
    if size == "tiny":
        return WhisperFlamingo(replace(WhisperFlamingoConfig.tiny(causal), dim=dim, mouth_roi=roi))
    if whisper_checkpoint or avhubert_checkpoint or flamingo_checkpoint:
        return WhisperFlamingo.from_pretrained(
            whisper=whisper_checkpoint,
            avhubert=avhubert_checkpoint,
            flamingo=flamingo_checkpoint,
            whisper_size=whisper_size,
            fusion_layers=fusion_layers,
            dim=dim,
            causal=causal,
            mouth_roi=roi,
        )
    config = WhisperFlamingoConfig.from_sizes(
        whisper_size or "small", avhubert_size, fusion_layers=fusion_layers, dim=dim, causal=causal, mouth_roi=roi
    )
    return WhisperFlamingo(config)
