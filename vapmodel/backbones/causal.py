"""Causal building blocks shared by the backbones.

MM-VAP predicts the future, so no feature at frame t may depend on an input after t.
Pretrained audio-visual encoders are non-causal in three places: centred temporal
convolutions, normalisations over the whole sequence, and unmasked attention. This module
gives drop-in replacements that keep the parameter names (so official checkpoints load
unchanged) and switch between the official behaviour (``causal=False``) and a causal one:

- :class:`CausalConv1d`, :class:`CausalConv2d`, :class:`CausalConv3d`: ``nn.ConvNd`` with
  the time axis padded on the left only when causal (see :func:`causal_padding`).
- :class:`GlobalLayerNorm`: Conv-TasNet's global layer norm (over channels and time); when
  causal, the cumulative layer norm (statistics over channels and frames <= t), bounded to
  the last ``context_frames`` frames once a context limit is set.
- :func:`cumulative_mean`: a running (windowed) mean over time, the causal replacement of
  a global average pool over time (e.g. squeeze-excitation).
- :func:`causal_attention_mask`: the mask that stops attention from looking ahead.

Every layer here that looks at the past goes through :mod:`.streaming`: its forward takes
the step's :class:`~.streaming.StepState` (``state=None`` offline), so it also runs a few
frames at a time with the stream's state passed in explicitly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .streaming import (
    Stateful,
    StepState,
    attention_mask,
    cumulative_mean,
    pad_time,
    windowed_mean,
    with_history,
)

__all__ = [
    "CausalConvMixin",
    "CausalConv1d",
    "CausalConv2d",
    "CausalConv3d",
    "GlobalLayerNorm",
    "causal_attention_mask",
    "causal_padding",
    "cumulative_mean",
    "pad_time",
    "set_causal",
]

_CONV_FUNCTIONS = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}


def causal_padding(kernel_size: int, stride: int = 1, dilation: int = 1) -> tuple[int, int]:
    """(left, right) time padding that makes a convolution causal.

    Output j of a strided convolution stands for input frames ``j*stride ... j*stride +
    stride - 1``; with this padding it sees only inputs up to the last of them. For
    stride 1 that is the usual left-only padding of ``dilation * (kernel_size - 1)``.
    The total is always ``dilation * (kernel_size - 1)``, so the output length is
    ``ceil(L / stride)``, as for a centred "same" convolution (a convolution with other
    padding, e.g. "valid", changes length in causal mode).
    """
    span = dilation * (kernel_size - 1)
    left = max(span - (stride - 1), 0)
    return left, span - left


class CausalConvMixin(Stateful):
    """Mixin for ``nn.ConvNd``: pad the time axis causally when ``self.causal`` is set.

    The base of the three causal convolutions (``isinstance`` checks use it). Its stream
    state is its input's last ``left padding`` frames (a fixed-shape tail, zeros at the start).
    """

    causal: bool
    time_dim: int

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        """Offline: pad time causally. Streaming: the last inputs of the earlier steps come
        first instead of the left padding (the new frames must fill whole stride blocks)."""
        if not self.causal:
            return super().forward(x)  # type: ignore[misc]
        n_spatial = x.dim() - 2
        time_dim = self.time_dim % x.dim()
        time_axis = time_dim - 2
        left, right = causal_padding(
            self.kernel_size[time_axis], self.stride[time_axis], self.dilation[time_axis]
        )
        if state is not None:
            if x.shape[time_dim] % self.stride[time_axis]:
                raise ValueError(f"a stream step must give whole stride blocks of {self.stride[time_axis]} frames")
            right = 0
        x = with_history(state, self.state_key, x, time_dim, keep=left, fill=0.0)
        pads: list[int] = []
        for axis in reversed(range(n_spatial)):
            pads += [0, right] if axis == time_axis else [self.padding[axis], self.padding[axis]]
        conv = _CONV_FUNCTIONS[n_spatial]
        return conv(F.pad(x, pads), self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def _check_padding(conv: nn.Module) -> None:
    if isinstance(conv.padding, str) or conv.padding_mode != "zeros":
        raise ValueError("causal convolutions need integer zero padding (not 'same'/'valid')")


class CausalConv1d(CausalConvMixin, nn.Conv1d):
    """``nn.Conv1d`` over (B, C, T); causal=True pads time on the left only.

    Same arguments and state-dict keys as ``nn.Conv1d`` plus ``causal``; with
    ``causal=False`` it is exactly ``nn.Conv1d`` with the given ``padding``.
    """

    def __init__(self, *args, causal: bool = True, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _check_padding(self)
        self.causal = causal
        self.time_dim = -1


class CausalConv2d(CausalConvMixin, nn.Conv2d):
    """``nn.Conv2d`` whose axis ``time_dim`` of the (B, C, H, W) input is time (default W)."""

    def __init__(self, *args, causal: bool = True, time_dim: int = -1, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _check_padding(self)
        self.causal = causal
        self.time_dim = time_dim


class CausalConv3d(CausalConvMixin, nn.Conv3d):
    """``nn.Conv3d`` whose axis ``time_dim`` of the (B, C, T, H, W) input is time (default T)."""

    def __init__(self, *args, causal: bool = True, time_dim: int = 2, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _check_padding(self)
        self.causal = causal
        self.time_dim = time_dim


class GlobalLayerNorm(Stateful, nn.Module):
    """Layer norm over channels and time of (B, C, T), affine per channel (Conv-TasNet gLN).

    Parameters ``gamma``/``beta`` of shape (1, C, 1) as in Conv-TasNet and TalkNet.
    With ``causal=True`` the statistics at frame t use only frames 0..t (cumulative layer
    norm, cLN), so the first frames are normalised with few statistics but never with
    future ones; with a context limit (``context_frames`` video frames, ``rate`` frames
    of this layer per video frame), only the last ``context_frames · rate`` frames: a
    bounded statistic that a stream keeps in a buffer.
    """

    def __init__(self, channels: int, eps: float = 1e-8, causal: bool = True, rate: int = 1) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(1, channels, 1))
        self.beta = nn.Parameter(torch.zeros(1, channels, 1))
        self.eps = eps
        self.causal = causal
        self.rate = rate
        self.context_frames: int | None = None

    def forward(self, x: Tensor, state: StepState | None = None) -> Tensor:
        if self.causal:
            window = None if self.context_frames is None else self.context_frames * self.rate
            moments = torch.cat([x.mean(dim=1, keepdim=True), x.pow(2).mean(dim=1, keepdim=True)], dim=1)
            mean, mean_sq = windowed_mean(state, self.state_key, moments, window).split(1, dim=1)
            var = (mean_sq - mean.pow(2)).clamp_min(0.0)
        else:
            mean = x.mean(dim=(1, 2), keepdim=True)
            var = (x - mean).pow(2).mean(dim=(1, 2), keepdim=True)
        return self.gamma * (x - mean) / torch.sqrt(var + self.eps) + self.beta


def causal_attention_mask(
    size: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.bool,
    max_context: int | None = None,
) -> Tensor:
    """(size, size) mask forbidding query i to attend to keys j > i.

    ``dtype=torch.bool`` gives ``True`` where attention is NOT allowed (the convention of
    ``nn.MultiheadAttention``'s ``attn_mask`` and ``F.scaled_dot_product_attention``'s
    inverse: pass ``~mask`` there). A float dtype gives an additive mask (0 allowed,
    -inf forbidden). ``max_context`` additionally forbids keys older than
    ``i - max_context`` frames (query i sees ``max_context + 1`` frames including itself).
    """
    index = torch.arange(size, device=device)
    forbidden = ~attention_mask(index, size, None if max_context is None else max_context + 1)
    if dtype == torch.bool:
        return forbidden
    return torch.zeros(size, size, device=device, dtype=dtype).masked_fill(forbidden, float("-inf"))


def set_causal(module: nn.Module, causal: bool) -> None:
    """Switch every sub-module with a ``causal`` attribute (convs, norms, blocks) at once."""
    for sub in module.modules():
        if hasattr(sub, "causal") and isinstance(sub.causal, bool):
            sub.causal = causal
