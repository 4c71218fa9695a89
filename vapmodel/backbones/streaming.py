"""Stream state and the bounded-context primitives that work both offline and incrementally.

A causal layer that looks at the past (a temporal convolution, a windowed statistic, an
attention) needs, when fed one frame at a time, what it saw of the earlier frames: the
last inputs of a convolution, the last values of a statistic, the cached keys and values
of an attention. Every such layer goes through :func:`with_history`, which

- offline (no stream active) gives the layer's input as the whole-sequence computation
  needs it (with the causal zero padding in front where asked), and
- while a :class:`StreamState` is active (``with state.active(): ...``) puts in front of
  the new frames the ones remembered from the stream's earlier calls, and remembers the
  last ``keep`` of them for the next call.

So one forward code path serves training windows, a whole session and a live stream, and
a stream's memory is bounded by what the layers keep (the context limit). The state
lives in the :class:`StreamState` object, never in the modules: several streams can run
over one model, from several threads (a :class:`~contextvars.ContextVar` holds the active
state per thread).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "StreamState",
    "active_stream",
    "attention_mask",
    "cached_attention",
    "cumulative_mean",
    "multihead_attention",
    "pad_time",
    "running_max",
    "set_context_frames",
    "windowed_max",
    "windowed_mean",
    "with_history",
]

_ACTIVE: ContextVar[StreamState | None] = ContextVar("vapmodel_stream_state", default=None)


class _History:
    """The last frames of one layer's input along one axis, in a preallocated tensor.

    Appending writes the new frames after the kept ones and returns a view of both (no
    copy of the past); the kept frames move to the front only when the tensor is full
    (every quarter of ``keep`` frames), so an append costs O(new frames) on average and the
    tensor holds at most 1.25 × ``keep`` frames plus one step.
    """

    def __init__(self, start: Tensor, dim: int) -> None:
        self.dim = dim
        self.storage = start
        self.begin, self.end = 0, start.shape[dim]

    def append(self, x: Tensor, keep: int) -> Tensor:
        n_new, length = x.shape[self.dim], self.end - self.begin
        if self.end + n_new > self.storage.shape[self.dim]:
            kept = self.storage.narrow(self.dim, self.begin, length)
            shape = list(x.shape)
            # room for a quarter of the kept frames more: they move every keep / 4 frames
            shape[self.dim] = max(keep + n_new + max(n_new, keep // 4), self.storage.shape[self.dim])
            storage = x.new_empty(shape)
            storage.narrow(self.dim, 0, length).copy_(kept)
            self.storage, self.begin, self.end = storage, 0, length
        self.storage.narrow(self.dim, self.end, n_new).copy_(x)
        self.end += n_new
        joined = self.storage.narrow(self.dim, self.begin, self.end - self.begin)
        self.begin = max(self.begin, self.end - keep)
        return joined

    def nbytes(self) -> int:
        return self.storage.numel() * self.storage.element_size()


class StreamState:
    """What every stateful layer remembers of one stream, keyed by the layer."""

    def __init__(self) -> None:
        self._memory: dict[Hashable, _History] = {}

    @contextmanager
    def active(self) -> Iterator[StreamState]:
        """Run the model incrementally on this stream inside the ``with`` block."""
        token = _ACTIVE.set(self)
        try:
            yield self
        finally:
            _ACTIVE.reset(token)

    def history(self, key: Hashable) -> _History | None:
        """The history kept under ``key`` (None before the layer's first step)."""
        return self._memory.get(key)

    def start_history(self, key: Hashable, history: _History) -> _History:
        self._memory[key] = history
        return history

    def clear(self) -> None:
        self._memory.clear()

    def nbytes(self) -> int:
        """Bytes held by the stream's buffers (bounded by the context limit)."""
        return sum(history.nbytes() for history in self._memory.values())


def active_stream() -> StreamState | None:
    """The stream being run in this thread, or None offline."""
    return _ACTIVE.get()


def with_history(key: Hashable, x: Tensor, dim: int, keep: int | None, fill: float | None = None) -> Tensor:
    """``x`` along ``dim`` preceded by its past: up to ``keep`` earlier frames.

    Offline: with ``fill``, ``keep`` frames of ``fill`` (a causal zero padding); without,
    nothing (the sequence starts here). Streaming: the last ``keep`` frames of the earlier
    calls (at the stream's start: ``fill`` frames as offline, or none), and the last
    ``keep`` frames of the result are remembered for the next call. ``keep=None`` means
    unbounded: fine offline, refused for a stream (its memory would grow without limit).
    """
    dim = dim % x.dim()
    state = active_stream()
    if state is None:
        if fill is None or not keep:
            return x
        return pad_time(x, keep, dim=dim, value=fill)
    if keep is None:
        raise ValueError(f"{_describe(key)} has no context limit: set one before streaming")
    if not keep:
        return x
    history = state.history(key)
    if history is None:
        start = x.narrow(dim, 0, 0)
        history = state.start_history(key, _History(start if fill is None else pad_time(start, keep, dim=dim, value=fill), dim))
    return history.append(x, keep)


def pad_time(x: Tensor, left: int, right: int = 0, dim: int = -1, value: float = 0.0) -> Tensor:
    """Pad ``x`` along ``dim`` with ``left`` frames before and ``right`` frames after."""
    dim = dim % x.dim()
    pads = [0, 0] * (x.dim() - 1 - dim) + [left, right]
    return F.pad(x, pads, value=value)


def _describe(key: Hashable) -> str:
    owner = key[0] if isinstance(key, tuple) else key
    return type(owner).__name__


def cumulative_mean(x: Tensor, dim: int = -1, window: int | None = None, last: int | None = None) -> Tensor:
    """Running mean along ``dim``: element t is the mean of elements max(0, t−window+1)…t.

    ``window=None``: of all elements 0…t. ``last``: only the means of the last ``last``
    elements (all by default; a stream step needs its new frames only). Sums are taken in
    float64 (as differences of a cumulative sum), so a window deep into an hour-long
    sequence is as exact as at its start.
    """
    dim = dim % x.dim()
    n = x.shape[dim]
    last = n if last is None else last
    first = n - last  # index of the first mean returned
    sums = x.to(torch.float64).cumsum(dim)
    means = sums.narrow(dim, first, last)
    if window is not None and window < n:
        full = n - max(first, window)  # means over a whole window: t >= window
        before = sums.narrow(dim, n - full - window, full)  # the sums just before those windows
        means = torch.cat([means.narrow(dim, 0, last - full), means.narrow(dim, last - full, full) - before], dim)
    shape = [1] * x.dim()
    shape[dim] = last
    counts = torch.arange(first + 1, n + 1, device=x.device, dtype=torch.float64).clamp_max(window or n)
    return (means / counts.view(shape)).to(x.dtype)


def running_max(x: Tensor, window: int | None = None) -> Tensor:
    """Running maximum along the last axis of (B, T): over the last ``window`` elements, or all."""
    if window is None:
        return x.cummax(dim=-1).values
    padded = F.pad(x.unsqueeze(1), (window - 1, 0), value=float("-inf"))
    return F.max_pool1d(padded, window, stride=1).squeeze(1)


def windowed_mean(key: Hashable, x: Tensor, window: int | None) -> Tensor:
    """:func:`cumulative_mean` along the last axis of ``x`` (…, n), one stream step at a time.

    Streaming, the last ``window − 1`` earlier values are kept and put in front.
    """
    joined = with_history(key, x, dim=-1, keep=None if window is None else window - 1)
    return cumulative_mean(joined, -1, window, last=x.shape[-1])


def windowed_max(key: Hashable, x: Tensor, window: int | None) -> Tensor:
    """:func:`running_max` of ``x`` (B, n), one stream step at a time (as :func:`windowed_mean`)."""
    joined = with_history(key, x, dim=-1, keep=None if window is None else window - 1)
    return running_max(joined, window)[..., joined.shape[-1] - x.shape[-1]:]


def multihead_attention(mha: nn.MultiheadAttention, query: Tensor, key: Tensor, context: int | None) -> Tensor:
    """Causal attention through ``mha`` within ``context`` frames, query and key (B, T, D).

    Offline it calls the module (so LoRA wrappers of it apply); streaming it projects only
    the new frames with the module's weights and keeps their keys and values (the KV cache),
    which needs a plain ``nn.MultiheadAttention`` (merge LoRA adapters first).
    """
    if active_stream() is None:
        frames = query.shape[1]
        allowed = attention_mask(torch.arange(frames, device=query.device), frames, context)
        if mha.batch_first:
            return mha(query, key, key, attn_mask=~allowed, need_weights=False)[0]
        query, key = query.transpose(0, 1), key.transpose(0, 1)
        return mha(query, key, key, attn_mask=~allowed, need_weights=False)[0].transpose(0, 1)
    if not isinstance(mha, nn.MultiheadAttention):
        raise TypeError(f"streaming needs a plain nn.MultiheadAttention, got {type(mha).__name__}: merge LoRA first")
    w_q, w_k, w_v = mha.in_proj_weight.chunk(3)
    b_q, b_k, b_v = mha.in_proj_bias.chunk(3)

    def heads(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        return F.linear(x, weight, bias).unflatten(-1, (mha.num_heads, -1)).transpose(1, 2)

    out = cached_attention(mha, heads(query, w_q, b_q), heads(key, w_k, b_k), heads(key, w_v, b_v), context)
    return mha.out_proj(out.transpose(1, 2).flatten(2))


def attention_mask(
    query_index: Tensor,
    n_keys: int,
    context: int | None,
    causal: bool = True,
    slopes: Tensor | None = None,
) -> Tensor:
    """Which keys each query may see: ``0 <= query_index[q] − j < context`` (causal).

    ``query_index`` (n_queries,) is each query's own frame as an index into the keys
    (frames of the same clock). Non-causal: ``|query_index[q] − j| < context``. Returns a
    bool mask (True = may attend, as ``scaled_dot_product_attention`` takes it) or, with
    ALiBi ``slopes`` (heads,), the additive bias (heads, n_queries, n_keys): −slope ×
    distance where allowed, −inf elsewhere.
    """
    keys = torch.arange(n_keys, device=query_index.device)
    distance = query_index[:, None] - keys[None, :]
    allowed = distance >= 0 if causal else torch.ones_like(distance, dtype=torch.bool)
    if context is not None:
        allowed &= distance.abs() < context
    if slopes is None:
        return allowed
    bias = -slopes.to(query_index.device)[:, None, None] * distance.abs()[None].float()
    return bias.masked_fill(~allowed[None], float("-inf"))


def cached_attention(
    key: Hashable,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    context: int | None,
    queries_per_key: int = 1,
    slopes: tuple[float, ...] | None = None,
    dropout: float = 0.0,
) -> Tensor:
    """Causal attention of q (B, h, n, d) over k, v (B, h, m, d) within ``context`` key frames.

    The queries are the last ``m`` key frames (``n = m · queries_per_key`` queries: several
    queries per key frame, e.g. 50 Hz audio over 25 Hz video). Streaming, the keys and
    values of the last ``context − 1`` earlier frames (the KV cache) come first. ``slopes``
    (one per head, a tuple so that the step masks can be cached) add the ALiBi bias.
    """
    keep = None if context is None else context - 1
    k = with_history((key, "k"), k, dim=2, keep=keep)
    v = with_history((key, "v"), v, dim=2, keep=keep)
    mask = _step_mask(q.shape[2], k.shape[2], context, queries_per_key, slopes, q.device, q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)


def _step_mask(n_queries: int, n_keys: int, context: int | None, queries_per_key: int,
               alibi: tuple[float, ...] | None, device: torch.device, dtype: torch.dtype) -> Tensor:
    """:func:`attention_mask` for queries at the end of the keys, cached while small (a
    stream asks for the same one every step)."""
    if n_queries * n_keys <= _MASK_CACHE_ELEMENTS:
        return _cached_step_mask(n_queries, n_keys, context, queries_per_key, alibi, device, dtype)
    return _cached_step_mask.__wrapped__(n_queries, n_keys, context, queries_per_key, alibi, device, dtype)


_MASK_CACHE_ELEMENTS = 1 << 16


@lru_cache(maxsize=64)
def _cached_step_mask(n_queries: int, n_keys: int, context: int | None, queries_per_key: int,
                      alibi: tuple[float, ...] | None, device: torch.device, dtype: torch.dtype) -> Tensor:
    first_new = n_keys - n_queries // queries_per_key
    query_index = first_new + torch.arange(n_queries, device=device) // queries_per_key
    slopes = None if alibi is None else torch.tensor(alibi, device=device)
    mask = attention_mask(query_index, n_keys, context, slopes=slopes)
    # a 4-D float mask (1, heads, n, m) lets scaled_dot_product_attention take its fused CPU
    # kernel (half the time of the one a 3-D mask gets, the same result to float rounding)
    return mask if slopes is None else mask.to(dtype)[None]


def set_context_frames(module: nn.Module, frames: int | None) -> None:
    """Set the context limit (in video frames) of every bounded layer under ``module``."""
    for sub in module.modules():
        if hasattr(sub, "context_frames"):
            sub.context_frames = frames
