"""The VAP objective: projection-window labels, their codec, next-speaker probabilities, losses.

Spec: ``docs/objective-and-events.md``. Two
speakers, channel 0 = A, channel 1 = B. The label of frame t encodes which of 4 future bins per speaker
(0.2/0.4/0.6/0.8 s by default) are active over frames t+1 … t+horizon; the class index is
``sum bit[c][b] * 2**(4c + b)`` (A is the low nibble, bit 0 = A's nearest bin). Frame
rate, bin durations and the activity threshold are parameters, so the same code serves
50 Hz (Ekstedt's VAP) and 25 Hz (MM-VAP).

Every function accepts numpy arrays or torch tensors and returns the same kind. The
numpy building blocks (bins, dialog states) live in :mod:`vapdata.dialog`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from functools import cached_property

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vapdata.constants import FRAME_HZ
from vapdata.dialog import DEFAULT_BIN_TIMES, N_DIALOG_STATES, bin_frames, dialog_state

ArrayLike = np.ndarray | Tensor

DEFAULT_THRESHOLD = 0.5
N_SPEAKERS = 2
PROB_EPS = 1e-5


class VAPCodec:
    """Encode voice activity into 2^(2·n_bins) projection-window classes and decode them back."""

    def __init__(
        self,
        frame_hz: float,
        bin_times: Sequence[float] = DEFAULT_BIN_TIMES,
        threshold: float = DEFAULT_THRESHOLD,
    ) -> None:
        self.frame_hz = frame_hz
        self.bin_times = tuple(bin_times)
        self.threshold = threshold
        self.bin_frames = bin_frames(self.bin_times, frame_hz)
        if min(self.bin_frames) < 1:
            raise ValueError(
                f"bins {self.bin_times} s at {frame_hz} Hz give {self.bin_frames} frames; "
                "every bin needs at least one frame"
            )
        self.horizon_frames = sum(self.bin_frames)
        self.n_bins = len(self.bin_frames)
        self.n_classes = 2 ** (N_SPEAKERS * self.n_bins)

    def __repr__(self) -> str:
        return (
            f"VAPCodec(frame_hz={self.frame_hz}, bin_times={self.bin_times}, "
            f"threshold={self.threshold})"
        )

    def encode(self, va: ArrayLike) -> ArrayLike:
        """Labels (N − horizon,) or (B, N − horizon), int64, from VA (N, 2) or (B, N, 2)."""
        vat, was_numpy = _to_torch(va)
        squeeze = vat.ndim == 2
        if squeeze:
            vat = vat.unsqueeze(0)
        if vat.ndim != 3 or vat.shape[-1] != N_SPEAKERS:
            raise ValueError(f"VA must be (N, 2) or (B, N, 2), got {tuple(vat.shape)}")
        labels = self._encode_batch(vat)
        if squeeze:
            labels = labels[0]
        return labels.numpy() if was_numpy else labels

    def _encode_batch(self, va: Tensor) -> Tensor:
        n_labels = va.shape[1] - self.horizon_frames
        if n_labels < 1:
            raise ValueError(
                f"VA has {va.shape[1]} frames; labels need more than the "
                f"{self.horizon_frames}-frame horizon"
            )
        active = self._active_bins(va, n_labels)  # (B, n_labels, 2, n_bins) bool
        return (active.long() * self._bit_values(va.device)).sum(dim=(-1, -2))

    def _active_bins(self, va: Tensor, n_labels: int) -> Tensor:
        """Mean VA over each future bin >= threshold, via a cumulative sum (one pass)."""
        counts = va.to(torch.int64).cumsum(dim=1)
        counts = F.pad(counts, (0, 0, 1, 0))  # counts[:, i] = active frames in [0, i)
        edges = np.concatenate([[0], np.cumsum(self.bin_frames)])
        starts = torch.arange(n_labels, device=va.device) + 1  # frame t covers t+1 …
        per_bin = [
            counts[:, starts + int(hi)] - counts[:, starts + int(lo)]
            for lo, hi in zip(edges[:-1], edges[1:])
        ]
        per_bin = torch.stack(per_bin, dim=-1)  # (B, n_labels, 2, n_bins)
        widths = torch.tensor(self.bin_frames, dtype=torch.float32, device=va.device)
        return per_bin.to(torch.float32) / widths >= self.threshold

    def _bit_values(self, device: torch.device | None = None) -> Tensor:
        """2**(n_bins·c + b) arranged as (2, n_bins)."""
        exponents = torch.arange(N_SPEAKERS * self.n_bins, device=device)
        return (2**exponents).reshape(N_SPEAKERS, self.n_bins)

    def decode(self, idx: ArrayLike | int) -> ArrayLike:
        """Bin states (..., 2, n_bins) as int64 0/1 from class indices (...)."""
        idxt, was_numpy = _to_torch(idx)
        idxt = idxt.to(torch.int64)
        bits = (idxt[..., None, None] // self._bit_values(idxt.device)) % 2
        return bits.numpy() if was_numpy else bits

    @cached_property
    def class_bins(self) -> Tensor:
        """Bin states of every class, (n_classes, 2, n_bins) int64."""
        return self.decode(torch.arange(self.n_classes))

    @cached_property
    def state_of_class(self) -> Tensor:
        """Dialog state (0 only A, 1 none, 2 both, 3 only B) of each class's nearest bins."""
        nearest = self.class_bins[:, :, 0].numpy()
        return torch.from_numpy(dialog_state(nearest[:, 0], nearest[:, 1]))

    @cached_property
    def state_groups(self) -> Tensor:
        """(4, n_classes) bool: classes whose nearest bins show dialog state 0, 1, 2, 3."""
        states = torch.arange(N_DIALOG_STATES)[:, None]
        return self.state_of_class[None, :] == states

    def dialog_state_classes(self) -> list[Tensor]:
        """Class indices of each dialog-state group (only A, none, both, only B)."""
        return [torch.nonzero(group).flatten() for group in self.state_groups]

    def bin_counts(self, bins: Iterable[int]) -> Tensor:
        """(n_classes, 2) number of active bins per speaker within ``bins``."""
        return self.class_bins[:, :, list(bins)].sum(dim=-1)


def va_to_labels(
    va: ArrayLike,
    frame_hz: float,
    bin_times: Sequence[float] = DEFAULT_BIN_TIMES,
    threshold: float = DEFAULT_THRESHOLD,
) -> ArrayLike:
    """VAP class labels, int64 (N − horizon,) or (B, N − horizon), from VA (N, 2)/(B, N, 2)."""
    return VAPCodec(frame_hz, bin_times, threshold).encode(va)


def next_speaker_probs(probs: ArrayLike, bins: Iterable[int] = (0, 1)) -> ArrayLike:
    """Probability (..., 2) that each speaker holds the floor in ``bins``.

    score_c = sum_k P(k) · (active bins of c in class k within ``bins``);
    p_c = score_c / (score_A + score_B + 1e-5). ``probs`` (..., n_classes) are softmax
    outputs; bins (0, 1) give p_now, bins (2, 3) p_future.
    """
    codec = _codec_for_classes(probs.shape[-1])
    counts = codec.bin_counts(bins)
    if isinstance(probs, np.ndarray):
        scores = probs @ counts.numpy().astype(probs.dtype)
    else:
        scores = probs @ counts.to(device=probs.device, dtype=probs.dtype)
    return scores / (scores.sum(-1, keepdims=True) + PROB_EPS)


def p_now_p_future(probs: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
    """(p_now, p_future), each (..., 2), from 4-bin class probabilities."""
    return next_speaker_probs(probs, (0, 1)), next_speaker_probs(probs, (2, 3))


def vap_loss(logits: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean cross-entropy over the 256 classes; logits (B, T, K), labels (B, T).

    ``mask`` (B, T) bool marks frames that have a label (True = use); frames near the
    end of a session have none.
    """
    _check_frames(logits, labels, mask)
    nll = F.cross_entropy(logits.flatten(0, -2), labels.flatten().long(), reduction="none")
    return _masked_mean(nll, mask)


def va_loss(va_logits: Tensor, va: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean per-speaker BCE-with-logits of current voice activity; both (B, T, 2)."""
    _check_frames(va_logits, va, mask)
    bce = F.binary_cross_entropy_with_logits(va_logits, va.to(va_logits.dtype), reduction="none")
    if mask is not None:
        mask = mask[..., None].expand_as(bce)
    return _masked_mean(bce.flatten(), mask)


def semantic_loss(logits: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
    """L_sem: mean over frames of −log Σ_{k ∈ G(y)} p(k).

    G(y) is the set of classes whose nearest bins show the same dialog state (only A,
    none, both, only B) as the true label y. Computed with logsumexp for stability.
    """
    _check_frames(logits, labels, mask)
    codec = _codec_for_classes(logits.shape[-1])
    groups = codec.state_groups.to(logits.device)  # (4, K)
    true_state = codec.state_of_class.to(logits.device)[labels.long()]  # (B, T)
    log_probs = logits.float().log_softmax(dim=-1)
    in_group = groups[true_state]  # (B, T, K)
    group_log_prob = log_probs.masked_fill(~in_group, float("-inf")).logsumexp(dim=-1)
    return _masked_mean(-group_log_prob.flatten(), mask)


def _codec_for_classes(n_classes: int) -> VAPCodec:
    """A codec whose class count is ``n_classes`` (bin times only matter for their number)."""
    n_bins = int(round(np.log2(n_classes))) // N_SPEAKERS
    if 2 ** (N_SPEAKERS * n_bins) != n_classes:
        raise ValueError(f"{n_classes} classes is not 2**(2·n_bins)")
    return _CODECS.setdefault(n_bins, VAPCodec(FRAME_HZ, DEFAULT_BIN_TIMES[:1] * n_bins))


_CODECS: dict[int, VAPCodec] = {}


def _check_frames(prediction: Tensor, target: Tensor, mask: Tensor | None) -> None:
    frames = tuple(prediction.shape[:2])
    if tuple(target.shape[:2]) != frames or (mask is not None and tuple(mask.shape) != frames):
        raise ValueError(
            f"prediction {tuple(prediction.shape)}, target {tuple(target.shape)} and mask "
            f"{None if mask is None else tuple(mask.shape)} must share (B, T); slice the "
            "prediction to the labelled frames or pass a mask"
        )


def _masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return values.mean()
    weights = mask.flatten().to(values.dtype)
    return (values * weights).sum() / weights.sum().clamp(min=1)


def _to_torch(x: ArrayLike | int) -> tuple[Tensor, bool]:
    if isinstance(x, Tensor):
        return x, False
    return torch.as_tensor(np.asarray(x)), True


