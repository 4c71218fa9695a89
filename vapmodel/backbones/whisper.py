"""Whisper's audio encoder on unpadded windows, its log-mel front end, and checkpoint loaders.

The module mirrors openai-whisper's ``AudioEncoder`` (same parameter names, so official
checkpoints load as they are) with two differences that do not change its outputs:
inputs of any length up to 30 s are encoded without padding them to 30 s (the sinusoidal
position table is sliced, as Whisper-Flamingo does), and attention calls its
``query``/``key``/``value``/``out`` Linear layers so that LoRA can wrap them.

Outputs depend on the window length (attention sees the whole window), so window the
audio identically in training and inference.

Causal mode (``causal=True``) changes these things so that no output at a frame depends on
later audio: the STFT window ends at its hop instead of being centred on it (zero padding
on the left, no reflection), the ``max - 8`` floor of the log-mel uses the running maximum
up to each frame, ``conv1`` is padded on the left only and self-attention is masked.
``conv2`` (stride 2) already sees only the two input frames each output stands for. With a
context limit (``context_frames`` video frames, set by MM-VAP) the running maximum and the
attention see only that much past. Absolute positions would make a frame's features
depend on where its window starts (and end after 30 s), so causal mode adds the same
position, the table's first row, to every frame: the encoder becomes shift-invariant and
runs on sequences of any length, incrementally too, its stream state passed in explicitly
(see :mod:`.streaming`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.constants import SAMPLE_RATE, SAMPLES_PER_FRAME
from vapmodel.backbones.causal import CausalConv1d
from vapmodel.backbones.checkpoints import (
    CheckpointError,
    load_checkpoint,
    load_state_dict_strict,
    sub_state_dict,
)
from vapmodel.backbones.streaming import (
    Stateful,
    StepState,
    cached_attention,
    run_layer,
    windowed_max,
    with_history,
)

N_FFT = 400
HOP_LENGTH = 160  # 100 mel frames per second
MEL_FRAMES_PER_TOKEN = 2  # conv2 has stride 2: 50 encoder frames per second
MEL_FRAMES_PER_VIDEO_FRAME = SAMPLES_PER_FRAME // HOP_LENGTH  # 4
TOKENS_PER_VIDEO_FRAME = MEL_FRAMES_PER_VIDEO_FRAME // MEL_FRAMES_PER_TOKEN  # 2

__all__ = [
    "WHISPER_SIZES",
    "MultiHeadAttention",
    "ResidualAttentionBlock",
    "WhisperDims",
    "WhisperEncoder",
    "WhisperLogMel",
    "hf_to_openai_key",
    "load_whisper_encoder",
    "sinusoids",
    "whisper_dims_from_weights",
    "whisper_encoder_from_checkpoint",
    "whisper_weights",
]


@dataclass(frozen=True)
class WhisperDims:
    """Encoder sizes (openai-whisper's ``n_mels``, ``n_audio_ctx/state/head/layer``)."""

    n_mels: int = 80
    n_ctx: int = 1500
    width: int = 768
    heads: int = 12
    layers: int = 12


WHISPER_SIZES: dict[str, WhisperDims] = {
    "tiny": WhisperDims(width=384, heads=6, layers=4),
    "base": WhisperDims(width=512, heads=8, layers=6),
    "small": WhisperDims(width=768, heads=12, layers=12),
    "medium": WhisperDims(width=1024, heads=16, layers=24),
    "large-v1": WhisperDims(width=1280, heads=20, layers=32),
    "large-v2": WhisperDims(width=1280, heads=20, layers=32),
    "large-v3": WhisperDims(n_mels=128, width=1280, heads=20, layers=32),
    "large-v3-turbo": WhisperDims(n_mels=128, width=1280, heads=20, layers=32),
}
WHISPER_SIZES["large"] = WHISPER_SIZES["large-v2"]
WHISPER_SIZES["turbo"] = WHISPER_SIZES["large-v3-turbo"]


def _size_dims(size: str) -> WhisperDims:
    name = size.removesuffix(".en")
    if name not in WHISPER_SIZES:
        raise ValueError(f"unknown Whisper size {size!r}; choose one of {sorted(WHISPER_SIZES)}")
    return WHISPER_SIZES[name]


# --- log-mel ---------------------------------------------------------------------------


def _mel_filters(n_mels: int) -> Tensor:
    """Slaney-style mel filterbank (librosa's, as stored in Whisper): (n_mels, 201)."""
    from transformers.audio_utils import mel_filter_bank

    bank = mel_filter_bank(
        num_frequency_bins=1 + N_FFT // 2,
        num_mel_filters=n_mels,
        min_frequency=0.0,
        max_frequency=SAMPLE_RATE / 2,
        sampling_rate=SAMPLE_RATE,
        norm="slaney",
        mel_scale="slaney",
    )
    return torch.from_numpy(np.ascontiguousarray(bank.T)).float()


class WhisperLogMel(Stateful, nn.Module):
    """16 kHz audio (B, S) -> Whisper log-mel (B, n_mels, S // 160), normalised per sample.

    log10 power mel spectrogram, floored at (maximum - 8), then (x + 4) / 4. The maximum is
    taken per sample (openai-whisper takes it over the whole batch). Non-causal: centred
    STFT frames with reflection padding, exactly as Whisper; causal: frame m covers
    samples [160 m - 240, 160 m + 160) and the floor uses the running maximum (of the last
    ``context_frames`` video frames once a context limit is set).
    """

    def __init__(self, n_mels: int = 80, causal: bool = False) -> None:
        super().__init__()
        self.causal = causal
        self.context_frames: int | None = None
        self.register_buffer("window", torch.hann_window(N_FFT), persistent=False)
        self.register_buffer("filters", _mel_filters(n_mels), persistent=False)

    def forward(self, audio: Tensor, state: StepState | None = None) -> Tensor:
        audio = audio.float()
        if self.causal:
            audio = with_history(state, f"{self.state_key}.audio", audio, dim=-1, keep=N_FFT - HOP_LENGTH, fill=0.0)
            stft = torch.stft(audio, N_FFT, HOP_LENGTH, window=self.window, center=False, return_complex=True)
        else:
            stft = torch.stft(audio, N_FFT, HOP_LENGTH, window=self.window, return_complex=True)[..., :-1]
        mel = self.filters @ stft.abs().pow(2)
        log_mel = mel.clamp_min(1e-10).log10()
        if self.causal:
            window = None if self.context_frames is None else self.context_frames * MEL_FRAMES_PER_VIDEO_FRAME
            peak = windowed_max(state, f"{self.state_key}.peak", log_mel.amax(dim=1), window).unsqueeze(1)
        else:
            peak = log_mel.amax(dim=(1, 2), keepdim=True)
        return (torch.maximum(log_mel, peak - 8.0) + 4.0) / 4.0


# --- encoder ---------------------------------------------------------------------------


def sinusoids(length: int, channels: int, max_timescale: float = 10_000.0) -> Tensor:
    """Whisper's sinusoidal position table (length, channels): sines then cosines."""
    log_increment = np.log(max_timescale) / (channels // 2 - 1)
    inv_timescales = torch.exp(-log_increment * torch.arange(channels // 2))
    scaled_time = torch.arange(length)[:, None] * inv_timescales[None, :]
    return torch.cat([torch.sin(scaled_time), torch.cos(scaled_time)], dim=1)


class MultiHeadAttention(Stateful, nn.Module):
    """Whisper's attention (``key`` has no bias); self-attention or attention to ``context``."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(width, width)
        self.key = nn.Linear(width, width, bias=False)
        self.value = nn.Linear(width, width)
        self.out = nn.Linear(width, width)

    def _split_heads(self, x: Tensor) -> Tensor:
        return x.view(*x.shape[:2], self.heads, -1).transpose(1, 2)

    def forward(self, x: Tensor, context: Tensor | None = None, causal: bool = False,
                window: int | None = None, queries_per_key: int = 1, state: StepState | None = None) -> Tensor:
        """Attention from ``x`` to ``context`` (default: ``x`` itself). Causal: to its last
        ``window`` frames, ``queries_per_key`` frames of ``x`` per context frame; streaming,
        over the cached keys and values of the earlier frames too."""
        source = x if context is None else context
        q, k, v = (self._split_heads(p) for p in (self.query(x), self.key(source), self.value(source)))
        if causal:
            attended = cached_attention(state, self.state_key, q, k, v, window, queries_per_key)
        else:
            attended = F.scaled_dot_product_attention(q, k, v)
        return self.out(attended.transpose(1, 2).flatten(2))


class ResidualAttentionBlock(nn.Module):
    """Pre-LN Whisper encoder block: self-attention and a 4x GELU MLP, both residual."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(width, heads)
        self.attn_ln = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.mlp_ln = nn.LayerNorm(width)

    def forward(self, x: Tensor, causal: bool = False, window: int | None = None,
                state: StepState | None = None) -> Tensor:
        """Full attention, or causal attention to the last ``window`` frames (None: all)."""
        h = self.attn_ln(x)
        x = x + self.attn(h, causal=causal, window=window, state=state)
        return x + self.mlp(self.mlp_ln(x))


class WhisperEncoder(Stateful, nn.Module):
    """Whisper's audio encoder: log-mel (B, n_mels, M) -> (B, ceil(M / 2), width) at 50 Hz."""

    def __init__(self, dims: WhisperDims, causal: bool = False) -> None:
        super().__init__()
        self.dims = dims
        self.causal = causal
        self.context_frames: int | None = None  # video frames; attention sees 2 frames per video frame
        self.conv1 = CausalConv1d(dims.n_mels, dims.width, kernel_size=3, padding=1, causal=causal)
        # Causal padding of a stride-2 kernel 3 is Whisper's own (1, 1); the class streams it.
        self.conv2 = CausalConv1d(dims.width, dims.width, kernel_size=3, stride=2, padding=1, causal=causal)
        self.register_buffer("positional_embedding", sinusoids(dims.n_ctx, dims.width))
        self.blocks = nn.ModuleList(ResidualAttentionBlock(dims.width, dims.heads) for _ in range(dims.layers))
        self.ln_post = nn.LayerNorm(dims.width)

    def forward(self, mel: Tensor, state: StepState | None = None) -> Tensor:
        x = F.gelu(run_layer(self.conv2, F.gelu(run_layer(self.conv1, mel, state)), state)).transpose(1, 2)
        x = x + self._positions(x.shape[1]).to(x.dtype)
        window = None
        if self.causal and self.context_frames is not None:
            window = self.context_frames * TOKENS_PER_VIDEO_FRAME
        for block in self.blocks:
            x = block(x, self.causal, window, state)
        return self.ln_post(x)

    def _positions(self, frames: int) -> Tensor:
        """The position table's first ``frames`` rows; causal: its first row for every frame."""
        if self.causal:
            return self.positional_embedding[:1]
        if frames > self.dims.n_ctx:
            raise ValueError(
                f"{frames * MEL_FRAMES_PER_TOKEN} mel frames give {frames} encoder frames, more than Whisper's "
                f"{self.dims.n_ctx} positions (30 s); encode shorter windows"
            )
        return self.positional_embedding[:frames]


# --- loading ---------------------------------------------------------------------------

# Hugging Face transformers' encoder names -> openai-whisper's (the two checkpoint layouts read).
_HF_TO_OPENAI = (
    (r"^embed_positions\.weight$", "positional_embedding"),
    (r"^layers\.(\d+)\.self_attn\.q_proj\.", r"blocks.\1.attn.query."),
    (r"^layers\.(\d+)\.self_attn\.k_proj\.", r"blocks.\1.attn.key."),
    (r"^layers\.(\d+)\.self_attn\.v_proj\.", r"blocks.\1.attn.value."),
    (r"^layers\.(\d+)\.self_attn\.out_proj\.", r"blocks.\1.attn.out."),
    (r"^layers\.(\d+)\.self_attn_layer_norm\.", r"blocks.\1.attn_ln."),
    (r"^layers\.(\d+)\.fc1\.", r"blocks.\1.mlp.0."),
    (r"^layers\.(\d+)\.fc2\.", r"blocks.\1.mlp.2."),
    (r"^layers\.(\d+)\.final_layer_norm\.", r"blocks.\1.mlp_ln."),
    (r"^layer_norm\.", "ln_post."),
)


def hf_to_openai_key(key: str) -> str:
    """The openai-whisper name of a transformers ``WhisperEncoder`` parameter name."""
    for pattern, replacement in _HF_TO_OPENAI:
        key, count = re.subn(pattern, replacement, key)
        if count:
            break
    return key


def whisper_dims_from_weights(state: Mapping[str, Tensor], size: str | None = None) -> WhisperDims:
    """Encoder sizes read off its (openai-named) weights; ``size`` names and checks them.

    Weights do not store the number of heads: it comes from ``size`` or, without one,
    from the width (every Whisper size has 64-dimensional heads).
    """
    if "conv1.weight" not in state:
        raise CheckpointError("no Whisper encoder weights found (no conv1.weight)")
    width, n_mels = state["conv1.weight"].shape[:2]
    layers = len({key.split(".")[1] for key in state if key.startswith("blocks.")})
    n_ctx = state["positional_embedding"].shape[0] if "positional_embedding" in state else 1500
    found = WhisperDims(n_mels=n_mels, n_ctx=n_ctx, width=width, heads=width // 64, layers=layers)
    if size is None:
        return found
    named = _size_dims(size)
    if (named.width, named.layers, named.n_mels) != (found.width, found.layers, found.n_mels):
        raise CheckpointError(
            f"the checkpoint is not Whisper {size}: it has width {found.width}, "
            f"{found.layers} layers and {found.n_mels} mel bins, {size} has {named.width}, "
            f"{named.layers} and {named.n_mels}"
        )
    return replace(named, n_ctx=n_ctx)


def _read_hf_folder(folder: Path) -> tuple[WhisperDims, dict[str, Tensor]]:
    """Dims and openai-named encoder weights of a Hugging Face Whisper model folder."""
    config = json.loads((folder / "config.json").read_text())
    if config.get("encoder_ffn_dim", 4 * config["d_model"]) != 4 * config["d_model"]:
        raise CheckpointError(f"{folder}: encoder_ffn_dim must be 4 x d_model for a Whisper encoder")
    dims = WhisperDims(
        n_mels=config["num_mel_bins"],
        n_ctx=config["max_source_positions"],
        width=config["d_model"],
        heads=config["encoder_attention_heads"],
        layers=config["encoder_layers"],
    )
    weights: dict[str, Tensor] = {}
    for file in _hf_weight_files(folder):
        weights.update(load_checkpoint(file))
    prefix = next((k[: -len("conv1.weight")] for k in weights if k.endswith("encoder.conv1.weight")), None)
    if prefix is None:
        raise CheckpointError(f"{folder}: no encoder weights (no '*encoder.conv1.weight')")
    encoder = sub_state_dict(weights, prefix)
    return dims, {hf_to_openai_key(key): value for key, value in encoder.items()}


def _hf_weight_files(folder: Path) -> list[Path]:
    for index_name in ("model.safetensors.index.json", "pytorch_model.bin.index.json"):
        index = folder / index_name
        if index.is_file():
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            return [folder / shard for shard in shards]
    for name in ("model.safetensors", "pytorch_model.bin"):
        if (folder / name).is_file():
            return [folder / name]
    raise CheckpointError(f"{folder}: no model.safetensors or pytorch_model.bin")


def whisper_weights(
    checkpoint: Mapping, size: str | None = None, source: str = "checkpoint"
) -> tuple[WhisperDims, dict[str, Tensor]]:
    """Dims and encoder weights of a loaded openai-whisper or Whisper-Flamingo (Lightning) file."""
    if isinstance(checkpoint, Mapping) and "model_state_dict" in checkpoint and "dims" in checkpoint:
        stored = checkpoint["dims"]
        dims = WhisperDims(
            n_mels=stored["n_mels"],
            n_ctx=stored["n_audio_ctx"],
            width=stored["n_audio_state"],
            heads=stored["n_audio_head"],
            layers=stored["n_audio_layer"],
        )
        weights = sub_state_dict(checkpoint["model_state_dict"], "encoder.")
        if size is not None:
            whisper_dims_from_weights(weights, size)  # raises if the file is another size
        return dims, weights
    if isinstance(checkpoint, Mapping) and isinstance(checkpoint.get("state_dict"), Mapping):
        weights = sub_state_dict(checkpoint["state_dict"], "model.encoder.")
        return whisper_dims_from_weights(weights, size), weights
    raise CheckpointError(
        f"{source}: not an openai-whisper checkpoint ('dims' + 'model_state_dict') nor a "
        "Whisper-Flamingo Lightning checkpoint ('state_dict' with 'model.' keys)"
    )


def load_whisper_encoder(path: str | Path, size: str | None = None, causal: bool = False) -> WhisperEncoder:
    """Build a :class:`WhisperEncoder` from an official checkpoint and load it strictly.

    ``path``: an openai-whisper ``.pt`` (``dims`` + ``model_state_dict``), a Whisper-Flamingo
    Lightning ``.ckpt`` (``state_dict``, keys ``model.encoder.*``; its visual keys are
    skipped) or a Hugging Face Whisper folder (``config.json`` + weights). ``size``
    ("small", "large-v2", ...) fixes the head count for Lightning checkpoints and is
    checked against the weights. Any missing, unexpected or mis-shaped key raises
    :class:`CheckpointError` listing them.
    """
    path = Path(path)
    if not path.is_dir():
        return whisper_encoder_from_checkpoint(load_checkpoint(path), size, causal, source=str(path))
    dims, weights = _read_hf_folder(path)
    if size is not None:
        whisper_dims_from_weights(weights, size)
    return _strictly_loaded(dims, weights, causal, str(path))


def whisper_encoder_from_checkpoint(
    checkpoint: Mapping, size: str | None = None, causal: bool = False, source: str = "checkpoint"
) -> WhisperEncoder:
    """:func:`load_whisper_encoder` for an already loaded openai-whisper / Lightning checkpoint."""
    dims, weights = whisper_weights(checkpoint, size, source)
    return _strictly_loaded(dims, weights, causal, source)


def _strictly_loaded(dims: WhisperDims, weights: Mapping[str, Tensor], causal: bool, source: str) -> WhisperEncoder:
    encoder = WhisperEncoder(dims, causal=causal)
    load_state_dict_strict(encoder, weights, source=source, ignore=("video_",))  # Flamingo's visual keys
    return encoder
