"""VAP objective: labels, codec, next-speaker probabilities, losses and the segment rule."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import fixture_va

from vapdata.dialog import bin_frames
from vapdata.va import segments_to_va
from vapmodel.objective import (
    VAPCodec,
    next_speaker_probs,
    p_now_p_future,
    semantic_loss,
    va_loss,
    va_to_labels,
    vap_loss,
)

N_FIXTURE_SESSIONS = 12


def fixture_sessions(noxi_va_dir: Path) -> list[Path]:
    folders = sorted(p for p in noxi_va_dir.iterdir() if (p / "reference_labels.npz").is_file())
    assert len(folders) == N_FIXTURE_SESSIONS
    return folders


def brute_force_label(va: np.ndarray, t: int, frames: list[int], threshold: float = 0.5) -> int:
    """The label of frame t written straight from the spec, one bin at a time."""
    label, start = 0, t + 1
    for b, width in enumerate(frames):
        for c in range(2):
            if va[start : start + width, c].mean() >= threshold:
                label += 2 ** (4 * c + b)
        start += width
    return label


def va_with(n: int, spans: list[tuple[int, int, int]]) -> np.ndarray:
    va = np.zeros((n, 2), dtype=np.uint8)
    for start, end, channel in spans:
        va[start:end, channel] = 1
    return va


# --- fixtures (real NoXi VA and the reference code's output) ---------------------------


@pytest.mark.fixtures
def test_fixture_va_and_labels_match_reference(noxi_va_dir: Path) -> None:
    for folder in fixture_sessions(noxi_va_dir):
        ref = np.load(folder / "reference_labels.npz")
        va = fixture_va(folder, frame_hz=50)
        assert va.dtype == np.uint8
        np.testing.assert_array_equal(va, ref["va"], err_msg=folder.name)
        labels = va_to_labels(ref["va"], 50)
        assert labels.dtype == np.int64 and labels.shape == (len(ref["va"]) - 100,)
        np.testing.assert_array_equal(labels, ref["labels"], err_msg=folder.name)


@pytest.mark.fixtures
def test_fixture_p_now_p_future(noxi_va_dir: Path) -> None:
    ref = np.load(noxi_va_dir / "probs_reference.npz")
    probs = torch.softmax(torch.from_numpy(ref["logits"]), dim=-1)
    p_now, p_future = p_now_p_future(probs)
    np.testing.assert_allclose(p_now.numpy(), ref["p_now"], atol=1e-6)
    np.testing.assert_allclose(p_future.numpy(), ref["p_future"], atol=1e-6)
    p_now_np = next_speaker_probs(probs.numpy().astype(np.float64), bins=(0, 1))
    np.testing.assert_allclose(p_now_np, ref["p_now"], atol=1e-6)


# --- labels on hand-made VA ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("spans", "expected"),
    [
        ([], 0),  # silence
        ([(1, 11, 0)], 1),  # A only in bin 0
        ([(1, 101, 0)], 15),  # A in all bins
        ([(1, 11, 1)], 16),  # B only in bin 0
        ([(1, 101, 1)], 240),  # B in all bins
        ([(11, 31, 0), (61, 101, 1)], 2 + 128),  # A bin 1, B bin 3
    ],
)
def test_known_class_indices(spans: list[tuple[int, int, int]], expected: int) -> None:
    assert va_to_labels(va_with(101, spans), 50)[0] == expected


def test_current_frame_is_excluded_and_threshold_is_inclusive() -> None:
    assert va_to_labels(va_with(101, [(0, 1, 0)]), 50)[0] == 0  # only the current frame
    assert va_to_labels(va_with(101, [(1, 6, 0)]), 50)[0] == 1  # 5/10 = 0.5 counts
    assert va_to_labels(va_with(101, [(1, 5, 0)]), 50)[0] == 0  # 4/10 does not
    assert va_to_labels(va_with(101, [(1, 5, 0)]), 50, threshold=0.4)[0] == 1


@pytest.mark.parametrize("frame_hz", [50, 25])
def test_labels_equal_brute_force(frame_hz: int) -> None:
    rng = np.random.default_rng(frame_hz)
    # runs of random lengths, like speech, so every bin sees partial activity
    va = np.repeat(rng.integers(0, 2, size=(60, 2)), rng.integers(1, 12, size=60), axis=0)
    frames = bin_frames((0.2, 0.4, 0.6, 0.8), frame_hz)
    labels = va_to_labels(va, frame_hz=frame_hz)
    assert len(labels) == len(va) - sum(frames)
    expected = [brute_force_label(va, t, frames) for t in range(len(labels))]
    np.testing.assert_array_equal(labels, expected)


def test_frames_at_25_and_50_hz() -> None:
    assert VAPCodec(50).bin_frames == [10, 20, 30, 40]
    assert VAPCodec(25).bin_frames == [5, 10, 15, 20]
    assert VAPCodec(25).horizon_frames == 50
    # 25 Hz: A in the first 5 future frames is bin 0 only
    assert va_to_labels(va_with(51, [(1, 6, 0)]), frame_hz=25).tolist() == [1]
    assert va_to_labels(va_with(51, [(6, 16, 1)]), frame_hz=25).tolist() == [32]
    with pytest.raises(ValueError, match="at least one frame"):
        VAPCodec(frame_hz=2)


def test_batch_and_torch_in_same_kind_out() -> None:
    rng = np.random.default_rng(0)
    va = rng.integers(0, 2, size=(3, 130, 2)).astype(np.uint8)
    labels = va_to_labels(torch.from_numpy(va), 50)
    assert isinstance(labels, torch.Tensor) and labels.dtype == torch.int64
    assert labels.shape == (3, 30)
    np.testing.assert_array_equal(labels[1].numpy(), va_to_labels(va[1], 50))
    with pytest.raises(ValueError, match="horizon"):
        va_to_labels(va[0, :100], 50)


def test_decode_inverts_encode() -> None:
    codec = VAPCodec(50)
    bins = codec.decode(np.arange(256))
    assert bins.shape == (256, 2, 4)
    assert codec.decode(16).tolist() == [[0, 0, 0, 0], [1, 0, 0, 0]]
    # rebuild VA from each class's bins and encode it again
    va = np.zeros((256, 101, 2), dtype=np.uint8)
    edges = np.concatenate([[1], 1 + np.cumsum(codec.bin_frames)])
    for b in range(4):
        va[:, edges[b] : edges[b + 1], :] = bins[:, None, :, b]
    np.testing.assert_array_equal(codec.encode(va)[:, 0], np.arange(256))


def test_state_groups() -> None:
    codec = VAPCodec(50)
    groups = codec.state_groups
    assert groups.shape == (4, 256)
    assert groups.sum(dim=1).tolist() == [64, 64, 64, 64]
    assert groups.sum(dim=0).eq(1).all()
    classes = codec.dialog_state_classes()
    for state, member in [(0, 1), (0, 15), (1, 0), (1, 2), (2, 17), (3, 16), (3, 240)]:
        assert member in classes[state].tolist()
    assert 16 not in classes[0].tolist()


# --- next-speaker probabilities ------------------------------------------------------------


def test_next_speaker_probs_on_one_hot_classes() -> None:
    probs = np.zeros((3, 256))
    probs[0, 15] = 1.0  # A in every bin
    probs[1, 0b0100_0011] = 1.0  # A in bins 0,1 ; B in bin 2
    probs[2, 0] = 1.0  # silence contributes nothing
    p_now, p_future = p_now_p_future(probs)
    np.testing.assert_allclose(p_now, [[1, 0], [1, 0], [0, 0]], atol=1e-4)
    np.testing.assert_allclose(p_future, [[1, 0], [0, 1], [0, 0]], atol=1e-4)
    assert p_now[0, 0] < 1.0  # the 1e-5 in the denominator


def test_next_speaker_probs_weights_by_bin_count() -> None:
    probs = torch.zeros(256, dtype=torch.float64)
    probs[0b0000_0011] = 0.5  # A in 2 near bins
    probs[0b0001_0000] = 0.5  # B in 1 near bin
    p = next_speaker_probs(probs)
    torch.testing.assert_close(p, torch.tensor([1.0, 0.5], dtype=torch.float64) / (1.5 + 1e-5))


# --- losses ------------------------------------------------------------------------------


def test_vap_loss_is_masked_cross_entropy() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 5, 256)
    labels = torch.randint(0, 256, (2, 5))
    expected = F.cross_entropy(logits.reshape(-1, 256), labels.reshape(-1))
    torch.testing.assert_close(vap_loss(logits, labels), expected)
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1, 3:] = False
    garbage = labels.clone()
    garbage[1, 3:] = 0
    masked = F.cross_entropy(logits[mask], labels[mask])
    torch.testing.assert_close(vap_loss(logits, garbage, mask), masked)
    with pytest.raises(ValueError, match="share"):
        vap_loss(logits, labels[:, :4])


def test_va_loss_is_masked_bce() -> None:
    torch.manual_seed(1)
    logits = torch.randn(2, 4, 2)
    va = torch.randint(0, 2, (2, 4, 2))
    expected = F.binary_cross_entropy_with_logits(logits, va.float())
    torch.testing.assert_close(va_loss(logits, va), expected)
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    masked = F.binary_cross_entropy_with_logits(logits[mask], va[mask].float())
    torch.testing.assert_close(va_loss(logits, va, mask), masked)


def test_semantic_loss_toy_cases() -> None:
    # uniform prediction: every state group holds 64 of 256 classes -> -log(1/4)
    uniform = torch.zeros(1, 3, 256)
    labels = torch.tensor([[0, 1, 16]])
    torch.testing.assert_close(semantic_loss(uniform, labels), torch.tensor(math.log(4)))
    # all mass on class 1 (only A near): right for label 15 (only A), wrong for 16 (only B)
    peaked = torch.full((1, 2, 256), -30.0)
    peaked[..., 1] = 30.0
    near_zero = semantic_loss(peaked, torch.tensor([[15, 15]]))
    assert near_zero < 1e-6
    assert semantic_loss(peaked, torch.tensor([[16, 16]])) > 50


def test_semantic_loss_equals_explicit_sum() -> None:
    torch.manual_seed(2)
    logits = torch.randn(2, 6, 256)
    labels = torch.randint(0, 256, (2, 6))
    probs = logits.softmax(-1)

    def state(k: int) -> tuple[int, int]:
        return k & 1, (k >> 4) & 1  # nearest bin of A, of B

    expected = []
    for b in range(2):
        for t in range(6):
            same = [k for k in range(256) if state(k) == state(int(labels[b, t]))]
            expected.append(-torch.log(probs[b, t, same].sum()))
    torch.testing.assert_close(semantic_loss(logits, labels), torch.stack(expected).mean())
    mask = torch.zeros(2, 6, dtype=torch.bool)
    mask[0, 2] = True
    torch.testing.assert_close(semantic_loss(logits, labels, mask), expected[2])


# --- segments -> frames ------------------------------------------------------------------


def test_segments_to_va_reference_rule() -> None:
    va = segments_to_va([[(0.1, 0.58)], [(0.5, 1.0), (1.2, 5.0)]], duration=1.3, frame_hz=50)
    assert va.shape == (65, 2) and va.dtype == np.uint8
    # int(0.58 / 0.02) = 28 (float error), so frame 28 stays silent
    assert va[:, 0].nonzero()[0].tolist() == list(range(5, 28))
    assert va[25:50, 1].all() and not va[50:60, 1].any() and va[60:, 1].all()
    va25 = segments_to_va([[(0.5, 1.0)]], duration=2.0, frame_hz=25)
    assert va25.shape == (50, 1) and va25[:, 0].nonzero()[0].tolist() == list(range(12, 25))
