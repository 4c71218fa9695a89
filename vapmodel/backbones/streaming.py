"""Explicit stream state and the bounded-context primitives that work offline and incrementally.

A causal layer that looks at the past (a temporal convolution, a windowed statistic, an
attention) needs, when fed a few frames at a time, what it saw of the earlier frames: the
last inputs of a convolution, the last values of a statistic, the keys and values of an
attention. A stream's memory is a plain :data:`State`, a ``dict[str, Tensor]`` keyed by
the layers' names (:func:`name_state_layers`), passed into a step and returned by it:

    outputs, state = model.step(audio, faces, state)        # state = {} at the stream's start

Inside the step a :class:`StepState` carries it down to the layers: each reads its entry
from the state passed in and writes its new entry into the step's result, so a step is a
pure function of (inputs, state): the state passed in is never changed. Every such layer
goes through :func:`with_history`, which puts the remembered frames in front of the new
ones. Offline (``state=None``, training windows and whole sessions) the same function gives
what an empty state gives, so one forward code path serves training, a whole session and
a live stream.

Two kinds of entries, both bounded by the context limit:

- *padded tails* (``fill`` given: causal convolutions, the MFCC / log-mel framing tail):
  exactly ``keep`` frames from the first step on (the causal zero padding at the start),
  so their shapes are fixed and zeros of that shape are the same as no entry;
- *windowed histories* (KV caches, windowed-statistic buffers, CPC's recurrent window):
  grow to ``keep`` frames over the first steps, then stay at ``keep``. A KV cache's entry
  is a view of a buffer with room for more frames, which the next step fills in place
  behind the view (so the views handed out never change; a second step from the same
  state copies instead).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "State",
    "Stateful",
    "StepState",
    "attention_mask",
    "cached_attention",
    "cumulative_mean",
    "multihead_attention",
    "name_state_layers",
    "pad_time",
    "run_layer",
    "run_layers",
    "running_max",
    "set_context_frames",
    "state_nbytes",
    "windowed_max",
    "windowed_mean",
    "with_history",
]

State = dict[str, Tensor]  # one stream's memory: layer name (+ suffix) -> tensor


class Stateful:
    """Mixin of a module whose forward takes the step's :class:`StepState` (``state=None``
    offline); ``state_key`` is its name in the state (set by :func:`name_state_layers`)."""

    state_key: str = ""


def name_state_layers(root: nn.Module, prefix: str = "") -> None:
    """Name every :class:`Stateful` module under ``root`` after its path (``prefix.path``)."""
    for name, module in root.named_modules():
        if isinstance(module, Stateful):
            module.state_key = ".".join(part for part in (prefix, name) if part) or type(module).__name__


class StepState:
    """One step's view of a stream: the :data:`State` passed in (read only) and the entries
    the step writes (:meth:`result` merges them into a new state)."""

    def __init__(self, state: Mapping[str, Tensor] | None = None) -> None:
        self.before: Mapping[str, Tensor] = state or {}
        self.after: State = {}

    def get(self, key: str) -> Tensor | None:
        return self.before.get(key)

    def put(self, key: str, value: Tensor) -> None:
        if key in self.after:
            raise ValueError(f"stream state {key!r} written twice in one step: name the layers "
                             "(name_state_layers) so that every stateful layer has its own key")
        self.after[key] = value

    def result(self) -> State:
        """The stream's state after this step (a new dict; the one passed in is unchanged)."""
        return {**self.before, **self.after}


def state_nbytes(state: Mapping[str, Tensor]) -> int:
    """Bytes of a stream state's tensors (the frames it holds; the buffers behind its KV
    caches have room for a quarter more, at least 16 frames, not counted here)."""
    return sum(value.numel() * value.element_size() for value in state.values())


def run_layer(module: nn.Module, x: Tensor, state: StepState | None) -> Tensor:
    """``module(x)``, with the step's state for a :class:`Stateful` module."""
    if state is None or not isinstance(module, Stateful):
        return module(x)
    return module(x, state)


def run_layers(modules: nn.Module, x: Tensor, state: StepState | None) -> Tensor:
    """An ``nn.Sequential``'s layers in turn, passing the step's state to those that keep one."""
    for module in modules:
        x = run_layer(module, x, state)
    return x


def with_history(
    state: StepState | None, key: str, x: Tensor, dim: int, keep: int | None, fill: float | None = None,
    spare: int = 0,
) -> Tensor:
    """``x`` along ``dim`` preceded by up to ``keep`` earlier frames of the stream.

    ``state`` None (offline) behaves as an empty state: with ``fill``, ``keep`` frames of
    ``fill`` (a causal padding), without, nothing (the sequence starts here). With a state,
    the frames kept under ``key`` come first, and the last ``keep`` frames of the result are
    written back (with ``fill`` always exactly ``keep`` frames). ``keep=None`` means
    unbounded: fine offline, refused for a stream (its memory would grow without limit).

    ``spare`` (a windowed history whose reader takes strided tensors, such as a KV cache):
    the history lives in a buffer of ``keep + spare`` frames, and a step writes its frames
    into the room behind it instead of copying the whole history (:class:`_Room`); the
    result and the entry are views of that buffer.
    """
    dim = dim % x.dim()
    if state is None:
        if fill is None or not keep:
            return x
        return pad_time(x, keep, dim=dim, value=fill)
    if keep is None:
        raise ValueError(f"{key} has no context limit: set one before streaming")
    if not keep:
        return x
    past = state.get(key)
    if past is None:
        past = x.narrow(dim, 0, 0) if fill is None else pad_time(x.narrow(dim, 0, 0), keep, dim=dim, value=fill)
    if spare and fill is None and not (torch.jit.is_tracing() or torch.compiler.is_compiling()):
        joined, kept = _Room.extend(past, x, dim, keep, keep + spare)
        state.put(key, kept)
        return joined
    joined = torch.cat([past, x], dim)
    # the last `keep` frames (all while fewer), as a slice an exported graph keeps for any length
    kept = joined[(slice(None),) * dim + (slice(-keep, None),)]
    # a view, unless the step brought more frames than are kept: no long chunk stays alive behind it
    state.put(key, kept.clone() if x.shape[dim] > keep else kept)
    return joined


def pad_time(x: Tensor, left: int, right: int = 0, dim: int = -1, value: float = 0.0) -> Tensor:
    """Pad ``x`` along ``dim`` with ``left`` frames before and ``right`` frames after."""
    dim = dim % x.dim()
    pads = [0, 0] * (x.dim() - 1 - dim) + [left, right]
    return F.pad(x, pads, value=value)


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
    # slices counted from the end, no branch on the length: an exported step holds for any history length
    along = (slice(None),) * dim
    sums = x.to(torch.float64).cumsum(dim)
    means = sums[(*along, slice(-last, None))]
    if window is not None:  # minus the sum just before each window (0 before the start)
        means = means - pad_time(sums[(*along, slice(None, -window))], last, dim=dim)[(*along, slice(-last, None))]
    shape = [1] * x.dim()
    shape[dim] = last
    counts = torch.arange(last, device=x.device, dtype=torch.float64) + (n - last + 1)
    if window is not None:
        counts = counts.clamp_max(window)
    return (means / counts.view(shape)).to(x.dtype)


def running_max(x: Tensor, window: int | None = None) -> Tensor:
    """Running maximum along the last axis of (B, T): over the last ``window`` elements, or all."""
    if window is None:
        return x.cummax(dim=-1).values
    padded = F.pad(x.unsqueeze(1), (window - 1, 0), value=float("-inf"))
    return F.max_pool1d(padded, window, stride=1).squeeze(1)


def windowed_mean(state: StepState | None, key: str, x: Tensor, window: int | None) -> Tensor:
    """:func:`cumulative_mean` along the last axis of ``x`` (…, n), one stream step at a time.

    Streaming, the last ``window − 1`` earlier values are kept and put in front; a short
    step sums each new value's window directly (the same means to float rounding).
    """
    joined = with_history(state, key, x, dim=-1, keep=None if window is None else window - 1)
    last = x.shape[-1]
    if state is None or window is None or last > _SUMMED_STEP:
        return cumulative_mean(joined, -1, window, last=last)
    # a short step: each new value's window summed directly, by slices from the end (fewer and
    # cheaper operations than a cumulative sum over the window; an exported step holds at any length)
    values = joined.to(torch.float64)
    sums = torch.stack([values[..., -(window + last - 1 - j) : -(last - 1 - j) or None].sum(-1) for j in range(last)], -1)
    counts = (torch.arange(last, device=x.device, dtype=torch.float64) + (joined.shape[-1] - last + 1)).clamp_max(window)
    return (sums / counts).to(x.dtype)


_SUMMED_STEP = 4  # new values up to which a stream step's windowed mean sums each window itself


def windowed_max(state: StepState | None, key: str, x: Tensor, window: int | None) -> Tensor:
    """:func:`running_max` of ``x`` (B, n), one stream step at a time (as :func:`windowed_mean`)."""
    joined = with_history(state, key, x, dim=-1, keep=None if window is None else window - 1)
    return running_max(joined, window)[..., joined.shape[-1] - x.shape[-1]:]


def multihead_attention(
    mha: nn.MultiheadAttention, query: Tensor, key: Tensor, context: int | None,
    state: StepState | None = None, state_key: str = "",
) -> Tensor:
    """Causal attention through ``mha`` within ``context`` frames, query and key (B, T, D).

    Offline it calls the module (so LoRA wrappers of it apply); streaming it projects only
    the new frames with the module's weights and keeps their keys and values (the KV cache,
    under ``state_key``), which needs a plain ``nn.MultiheadAttention`` (merge LoRA first).
    """
    if state is None:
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

    out = cached_attention(state, state_key, heads(query, w_q, b_q), heads(key, w_k, b_k), heads(key, w_v, b_v),
                           context)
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
    state: StepState | None,
    key: str,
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
    values of the last ``context − 1`` earlier frames (the KV cache, ``key.k`` and ``key.v``
    in the state) come first, kept in buffers with room that each step appends to in place
    (:func:`with_history`'s ``spare``: no copy of the cache per step). ``slopes`` (one per
    head, a tuple so that the step masks can be cached) add the ALiBi bias.
    """
    keep = None if context is None else context - 1
    spare = 0 if keep is None else max(16, keep // 4)  # an in-place append; a copy every `spare` frames
    k = with_history(state, f"{key}.k", k, dim=2, keep=keep, spare=spare)
    v = with_history(state, f"{key}.v", v, dim=2, keep=keep, spare=spare)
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


class _Room:
    """A windowed history's buffer with room for more frames, and how far it is written.

    A state's entry is a view of the buffer (its ``_ROOM`` attribute: the buffer and the
    frame where the view ends). A step whose history ends where the buffer is written so far
    takes the room behind it and appends its frames in place: the views already handed out
    keep their values, so the state passed in is unchanged. A second step from the same state
    (a branch) finds the room taken and copies the history into a new buffer, as does a step
    with no room left (once every ``capacity − keep`` frames), with more frames than the
    buffer holds, or that records gradients (autograd must not see a shared buffer change).
    """

    __slots__ = ("buffer", "written", "lock")

    def __init__(self, like: Tensor, dim: int, capacity: int, frames: Tensor) -> None:
        self.buffer = like.new_empty(like.shape[:dim] + (capacity,) + like.shape[dim + 1:])
        self.written = frames.shape[dim]
        self.lock = threading.Lock()
        self.buffer.narrow(dim, 0, self.written).copy_(frames)

    def take(self, end: int, frames: int, dim: int) -> bool:
        """Claim ``frames`` frames of room after frame ``end`` (True: nobody wrote there yet)."""
        with self.lock:
            if self.written != end or end + frames > self.buffer.shape[dim]:
                return False
            self.written = end + frames
            return True

    @classmethod
    def extend(cls, past: Tensor, x: Tensor, dim: int, keep: int, capacity: int) -> tuple[Tensor, Tensor]:
        """``cat([past, x], dim)`` and its last ``keep`` frames (the new entry), views of
        ``past``'s buffer where it has room, else of a new one of ``capacity`` frames."""
        n, m = past.shape[dim], x.shape[dim]
        room, end = getattr(past, _ROOM, (None, 0))
        writable = room is not None and not (torch.is_grad_enabled() and (x.requires_grad or past.requires_grad))
        if writable and room.buffer.is_inference() and not torch.is_inference_mode_enabled():
            writable = False  # an inference tensor changes only in inference mode
        if writable and room.take(end, m, dim):
            room.buffer.narrow(dim, end, m).copy_(x)
            stop = end + m
        elif n + m <= capacity:
            room, stop = cls(x, dim, capacity, torch.cat([past, x], dim)), n + m
        else:  # more frames than the buffer holds: only the entry moves into a new buffer
            joined = torch.cat([past, x], dim)
            room = cls(x, dim, capacity, joined.narrow(dim, n + m - keep, keep))
            return joined, _room_view(room, dim, 0, keep)
        length = min(keep, n + m)
        return room.buffer.narrow(dim, stop - n - m, n + m), _room_view(room, dim, stop - length, length)


_ROOM = "_stream_room"  # attribute of a history view: (its _Room, the frame of the buffer where the view ends)


def _room_view(room: _Room, dim: int, start: int, length: int) -> Tensor:
    view = room.buffer.narrow(dim, start, length)
    setattr(view, _ROOM, (room, start + length))
    return view
