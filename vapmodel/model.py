"""MM-VAP: a shared per-speaker backbone, causal inter-speaker attention, VAP and VA heads.

Shapes (B batch, T frames at the model rate, 2 speakers, D = ``ModelConfig.dim``)::

    audio (B, 2, 640·T), faces (B, 2, T, 112, 112)
      -> backbone per speaker      H (B, 2, T, dim_backbone) -> projected to (B, 2, T, D)
      -> inter-speaker layers      self-attention within a speaker, cross-attention to the
                                   other one, both with ALiBi and a context limit in seconds
      -> z = Linear(concat(x_A, x_B))                     (B, T, D)
      -> VAP head: 256 projection-window classes          (B, T, 256)
      -> VA head: one logit per speaker (from x_A, x_B)   (B, T, 2)

The inter-speaker layers are shared between the speakers, so swapping the speakers'
inputs swaps their streams. Causal by default: with ``causal: false`` every attention
also looks ahead within the context limit (the paper's non-causal setting). A causal
model bounds its backbone by the same context limit (every attention, windowed
statistic and recurrent window; see docs/backbones.md) and runs incrementally:
:meth:`MMVAP.step` is one stream step, ``(inputs, state) -> (outputs, state)`` with the
stream's state an explicit ``dict[str, Tensor]`` (:mod:`vapmodel.backbones.streaming`), and
gives the same outputs as :meth:`MMVAP.predict` (:mod:`vapmodel.stream` drives it live).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.constants import NO_FACE_GREY, SAMPLES_PER_FRAME
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.streaming import (
    State,
    Stateful,
    StepState,
    attention_mask,
    cached_attention,
    name_state_layers,
    set_context_frames,
)
from vapmodel.config import Config, LossConfig, ModelConfig
from vapmodel.frontend import FrontendStep
from vapmodel.frontend import encode as encode_backbone
from vapmodel.objective import VAPCodec, semantic_loss, va_loss, vap_loss


@dataclass
class ModelOutput:
    """Logits of one forward pass."""

    vap_logits: Tensor  # (B, T, n_classes)
    va_logits: Tensor  # (B, T, 2)


def alibi_slopes(heads: int) -> tuple[float, ...]:
    """Per-head ALiBi slopes 2^(-8 i / heads), i = 1 … heads (the geometric sequence of ALiBi)."""
    return tuple(2.0 ** (-8.0 * (i + 1) / heads) for i in range(heads))


def attention_bias(
    n_frames: int, slopes: Tensor, context_frames: int, causal: bool, device: torch.device | None = None
) -> Tensor:
    """Additive attention bias (heads, T, T): −slope·distance inside the context, −inf outside.

    Query i may attend key j when 0 <= i − j < context_frames (causal) or
    |i − j| < context_frames (non-causal). The diagonal is always allowed.
    """
    frames = torch.arange(n_frames, device=device)
    return attention_mask(frames, n_frames, context_frames, causal, slopes)


@dataclass(frozen=True)
class AttentionScope:
    """What the inter-speaker attentions may see: ALiBi slopes within a context limit.

    Non-causal, ``bias`` is the whole pass's :func:`attention_bias` (built once per forward).
    """

    slopes: tuple[float, ...]
    context_frames: int
    causal: bool
    bias: Tensor | None = None


FEW_ROWS = 4  # up to this many rows (a stream step's 2 speakers), a CPU linear runs as W·xᵀ


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """``F.linear(x, weight, bias)``; for a few rows on the CPU as (W·xᵀ)ᵀ, the same products
    in the kernel that reads the weight in its stored order (a stream step, whose weights
    come from memory, takes ~40 % less time in it; with more rows it is no faster)."""
    rows = x.numel() // x.shape[-1] if x.shape[-1] else 0
    if not 0 < rows <= FEW_ROWS or x.device.type != "cpu":
        return F.linear(x, weight, bias)
    columns = x.reshape(rows, -1).t()
    out = torch.mm(weight, columns) if bias is None else torch.addmm(bias[:, None], weight, columns)
    return out.t().contiguous().view(*x.shape[:-1], weight.shape[0])  # rows-first, as F.linear gives


class Linear(nn.Linear):
    """``nn.Linear`` (the same parameters and state-dict entries) through :func:`linear`."""

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias)


class Attention(Stateful, nn.Module):
    """Multi-head attention with explicit q/k/v/out Linear layers (so LoRA can target them)."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q_proj = Linear(dim, dim)
        self.k_proj = Linear(dim, dim)
        self.v_proj = Linear(dim, dim)
        self.out_proj = Linear(dim, dim)
        self._fused: tuple[tuple, Tensor, Tensor] | None = None  # see projections()

    def forward(self, x: Tensor, scope: AttentionScope, state: StepState | None = None, cross: bool = False) -> Tensor:
        """Attend from each speaker's stream in ``x`` (B, 2, T, D) to itself, or with ``cross``
        to the other speaker's, frame-aligned; streaming, also to the cached keys and values
        of the last ``context_frames − 1`` frames."""
        b, s, t, d = x.shape
        q, kv = self.projections(x).split((d, 2 * d), dim=-1)
        if cross:
            kv = kv.flip(1)  # A <-> B: the keys and values of the other speaker
        q, k, v = (part.reshape(b * s, t, self.heads, d // self.heads).transpose(1, 2) for part in (q, *kv.chunk(2, -1)))
        dropout = self.dropout if self.training else 0.0
        if scope.causal:
            out = cached_attention(state, self.state_key, q, k, v, scope.context_frames, slopes=scope.slopes,
                                   dropout=dropout)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=scope.bias.to(q.dtype), dropout_p=dropout)
        return self.out_proj(out.transpose(1, 2).reshape(b, s, t, d))

    def projections(self, x: Tensor) -> Tensor:
        """q, k and v of ``x`` side by side (…, 3D), as one matrix product where the three are
        plain Linear layers: their weights joined once and kept while they stay the same (a
        pass that trains them joins them every time, so their gradients flow)."""
        layers = (self.q_proj, self.k_proj, self.v_proj)
        if any(type(layer) is not Linear for layer in layers):  # adapted (LoRA): call each
            return torch.cat([layer(x) for layer in layers], dim=-1)
        params = [p for layer in layers for p in (layer.weight, layer.bias)]
        if torch.is_grad_enabled() and any(p.requires_grad for p in params):
            return linear(x, torch.cat(params[::2]), torch.cat(params[1::2]))
        version = (torch.is_inference_mode_enabled(),
                   *((p.data_ptr(), 0 if p.is_inference() else p._version) for p in params))
        if self._fused is None or self._fused[0] != version:
            self._fused = (version, torch.cat(params[::2]), torch.cat(params[1::2]))
        return linear(x, *self._fused[1:])


class InterSpeakerLayer(nn.Module):
    """Pre-LN block: self-attention in a speaker's stream, cross-attention to the other's, FFN."""

    def __init__(self, dim: int, heads: int, ffn_mult: int, dropout: float) -> None:
        super().__init__()
        self.self_norm = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads, dropout)
        self.cross_norm = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, heads, dropout)
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            Linear(dim, ffn_mult * dim), nn.GELU(), nn.Dropout(dropout), Linear(ffn_mult * dim, dim)
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, scope: AttentionScope, state: StepState | None = None) -> Tensor:
        """x (B, 2, T, D): both speakers; each attends to itself, then to the other speaker."""
        x = x + self.drop(self.self_attn(self.self_norm(x), scope, state))
        x = x + self.drop(self.cross_attn(self.cross_norm(x), scope, state, cross=True))
        return x + self.drop(self.ffn(self.ffn_norm(x)))


class MMVAP(nn.Module):
    """Multimodal VAP around any :class:`Backbone`."""

    def __init__(
        self,
        backbone: Backbone,
        config: ModelConfig | None = None,
        frame_hz: int = 25,
        bin_times: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8),
    ) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.frame_hz = frame_hz
        self.codec = VAPCodec(frame_hz, bin_times)
        if self.config.causal and not backbone.causal:
            raise ValueError(
                f"{type(backbone).__name__} is not causal; build it causal or set model.causal: false"
            )
        self.backbone = backbone
        if self.config.causal:
            set_context_frames(backbone, self.context_frames)
        dim = self.config.dim
        self.in_proj = nn.Identity() if backbone.dim == dim else Linear(backbone.dim, dim)
        self.layers = nn.ModuleList(
            InterSpeakerLayer(dim, self.config.heads, self.config.ffn_mult, self.config.dropout)
            for _ in range(self.config.layers)
        )
        self.slopes = alibi_slopes(self.config.heads)
        self.out_norm = nn.LayerNorm(dim)
        self.combine = Linear(2 * dim, dim)
        self.vap_head = Linear(dim, self.codec.n_classes)
        self.va_head = Linear(dim, 1)
        name_state_layers(self)

    @property
    def causal(self) -> bool:
        return self.config.causal

    @property
    def context_frames(self) -> int:
        return max(1, int(round(self.config.context_limit_s * self.frame_hz)))

    def head_modules(self) -> list[str]:
        """Names of the top-level modules MM-VAP adds around the backbone (always trainable)."""
        return [name for name, _ in self.named_children() if name != "backbone"]

    def input_features(self, audio: Tensor, faces: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        """Backbone features (B, 2, …) per speaker from audio (B, 2, S) and faces (B, 2, T, H, W).

        Applies the modality ablation first: ``audio`` blanks the faces to mid-grey,
        ``video`` silences the audio. No learnable weights: safe in loader workers.
        """
        inputs = self._audio(audio).flatten(0, 1), self._faces(faces).flatten(0, 1)
        features = self.backbone.features(*inputs, state)
        return _per_speaker(features, audio.shape[:2])

    def trunk_input_features(self, audio: Tensor) -> dict[str, Tensor]:
        """The trunk's features (B, 2, …) from audio (B, 2, S) alone, for a backbone with a
        frontend split whose outputs come from elsewhere (the feature cache)."""
        n_frames = audio.shape[-1] // SAMPLES_PER_FRAME
        return _per_speaker(self.backbone.trunk_features(self._audio(audio).flatten(0, 1), n_frames), audio.shape[:2])

    def frontend_input_features(self, faces: Tensor) -> dict[str, Tensor]:
        """The frontend's inputs (B, 2, T, …) from faces (B, 2, T, H, W) alone (a window's lead-in)."""
        return _per_speaker(self.backbone.frontend_features(self._faces(faces).flatten(0, 1)), faces.shape[:2])

    def _audio(self, audio: Tensor) -> Tensor:
        """The audio the model hears: silence under the ``video`` modality ablation."""
        return torch.zeros_like(audio) if self.config.modality == "video" else audio

    def _faces(self, faces: Tensor) -> Tensor:
        """The faces the model sees: mid-grey under the ``audio`` modality ablation."""
        return torch.full_like(faces, NO_FACE_GREY) if self.config.modality == "audio" else faces

    def forward(self, features: dict[str, Tensor], state: StepState | None = None,
                frontend: FrontendStep | None = None) -> ModelOutput:
        """Logits from per-speaker features (each (B, 2, …), as :meth:`input_features` gives);
        ``state``: the step's stream state (None offline), ``frontend``: see :meth:`step`."""
        first = next(iter(features.values()))
        b, s = first.shape[:2]
        flat = {k: v.flatten(0, 1) for k, v in features.items()}
        embeddings = encode_backbone(self.backbone, flat, state, frontend)
        x = self.in_proj(embeddings).unflatten(0, (b, s))  # (B, 2, T, D)
        bias = None
        if not self.causal:
            bias = attention_bias(x.shape[2], torch.tensor(self.slopes), self.context_frames, False, x.device)
        scope = AttentionScope(self.slopes, self.context_frames, self.causal, bias)
        for layer in self.layers:
            x = layer(x, scope, state)
        x = self.out_norm(x)
        z = self.combine(torch.cat([x[:, 0], x[:, 1]], dim=-1))
        return ModelOutput(vap_logits=self.vap_head(z), va_logits=self.va_head(x).squeeze(-1).transpose(1, 2))

    def predict(self, audio: Tensor, faces: Tensor) -> ModelOutput:
        """Forward pass from raw audio (B, 2, 640·T) and faces (B, 2, T, 112, 112).

        One pass over all T frames, however long (a training window or a whole session):
        every attention and statistic is bounded by the same context limit, so a causal
        model gives frame t the output that :meth:`step` gives it when fed the frames a few at
        a time from an empty state (offline is that computation with no state kept).
        """
        return self(self.input_features(audio, faces))

    def step(self, audio: Tensor, faces: Tensor, state: Mapping[str, Tensor],
             frontend: FrontendStep | None = None) -> tuple[ModelOutput, State]:
        """One stream step: the outputs of the next T frames and the stream's new state.

        ``audio`` (B, 2, 640·T), ``faces`` (B, 2, T, 112, 112) as :meth:`predict` takes them;
        ``state``: what the previous step returned (``{}`` at the stream's start), left
        unchanged. ``frontend``: a callable ``(inputs, state) -> (outputs, frontend_state)``
        that replaces the backbone's torch frontend (an exported engine), as
        :func:`vapmodel.frontend.frontend_step` defines it. Needs a causal model with LoRA
        merged (:func:`vapmodel.stream.prepare_model`).
        """
        carry = StepState(state)
        output = self(self.input_features(audio, faces, carry), carry, frontend)
        return output, carry.result()

    def train(self, mode: bool = True) -> MMVAP:
        """Keep a frozen or LoRA-adapted backbone in eval mode (its normalisation statistics stay)."""
        super().train(mode)
        if self.config.finetune != "full":
            self.backbone.eval()
        return self


def _per_speaker(features: dict[str, Tensor], batch_speakers: tuple[int, int]) -> dict[str, Tensor]:
    """Backbone features of (B·2, …) as (B, 2, …)."""
    return {name: value.unflatten(0, tuple(batch_speakers)) for name, value in features.items()}


def compute_losses(
    output: ModelOutput, va: Tensor, codec: VAPCodec, config: LossConfig, mask: Tensor | None = None
) -> dict[str, Tensor]:
    """L = L_VA + L_VAP + mu·L_sem for frames that have a full label window.

    ``va`` (B, T + horizon, 2) holds the VA of the input frames and of the future after
    them; frames whose label window runs past ``va`` get no label and are masked, as are
    frames where ``mask`` (B, T) is False.
    """
    n_frames = output.vap_logits.shape[1]
    labels = codec.encode(va)  # (B, len(va) - horizon)
    n_labelled = min(n_frames, labels.shape[1])
    labels = labels[:, :n_labelled]
    vap_logits = output.vap_logits[:, :n_labelled]
    label_mask = torch.ones_like(labels, dtype=torch.bool) if mask is None else mask[:, :n_labelled]
    losses = {
        "vap": vap_loss(vap_logits, labels, label_mask),
        "va": va_loss(output.va_logits[:, :n_labelled], va[:, :n_labelled], label_mask),
    }
    if config.semantic and config.mu > 0:
        losses["sem"] = semantic_loss(vap_logits, labels, label_mask)
    losses["loss"] = losses["va"] + losses["vap"] + config.mu * losses.get("sem", 0.0)
    return losses


def configure_finetuning(model: MMVAP) -> MMVAP:
    """Apply the fine-tuning mode: LoRA on the backbone's targets, a frozen backbone, or all weights.

    The layers MM-VAP adds (projection, inter-speaker attention, heads) and the backbone's
    ``new_modules`` stay trainable in every mode; only pretrained weights freeze (peft
    would otherwise freeze them too; docs/backbones.md, LoRA).
    """
    mode = model.config.finetune
    if mode == "lora":
        from vapmodel.lora import apply_lora

        apply_lora(model, r=model.config.lora_r, alpha=model.config.lora_alpha, report=False)
    else:
        model.backbone.requires_grad_(mode == "full")
        for name in model.backbone.new_modules:  # layers added around pretrained parts train in every mode
            model.backbone.get_submodule(name).requires_grad_(True)
    for name in model.head_modules():
        getattr(model, name).requires_grad_(True)
    # a frozen or LoRA backbone starts in eval mode: Lightning restores the modes modules
    # had before validation instead of calling MMVAP.train, so the mode must be right from here
    return model.train()


def build_model(config: Config, backbone: Backbone | None = None) -> MMVAP:
    """MM-VAP from a run config; builds the backbone by name unless one is given."""
    if backbone is None:
        from vapmodel.backbones import build_backbone

        options = dict(config.backbone.options)
        options.setdefault("causal", config.model.causal)
        warn_if_random(config)
        backbone = build_backbone(config.backbone.name, **options)
    model = MMVAP(backbone, config.model, config.data.frame_hz, tuple(config.data.bin_times))
    return configure_finetuning(model)


def warn_if_random(config: Config) -> None:
    """Say so when a full-size backbone has no pretrained checkpoint: LoRA on random weights is no fine-tuning."""
    options = config.backbone.options
    pretrained = any(key.endswith("checkpoint") and value for key, value in options.items())
    if options.get("size") != "tiny" and not pretrained:
        warnings.warn(
            f"backbone {config.backbone.name!r} has no pretrained checkpoint in backbone.options: it starts "
            "from random weights" + (" and LoRA adapts random weights" if config.model.finetune == "lora" else "")
            + "; pass --set backbone.options.<...>checkpoint=PATH (see docs/training.md)",
            stacklevel=2,
        )


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Total and trainable parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"total": total, "trainable": trainable}
