"""Shared causal building blocks: convolutions, cumulative layer norm, attention masks, and
their bounded, incremental forms (vapmodel.backbones.streaming)."""

from __future__ import annotations

import pytest
import torch
from helpers import in_chunks
from torch import nn

from vapmodel.backbones.causal import (
    CausalConv1d,
    CausalConv2d,
    CausalConv3d,
    GlobalLayerNorm,
    causal_attention_mask,
    causal_padding,
    cumulative_mean,
    pad_time,
    set_causal,
)
from vapmodel.backbones.streaming import (
    StepState,
    attention_mask,
    cached_attention,
    name_state_layers,
    running_max,
    set_context_frames,
    with_history,
)


def perturb_after(x: torch.Tensor, t: int, dim: int) -> torch.Tensor:
    """Copy of ``x`` with every element after index t along ``dim`` replaced."""
    y = x.clone()
    index = [slice(None)] * x.dim()
    index[dim] = slice(t + 1, None)
    y[tuple(index)] = torch.randn_like(y[tuple(index)]) * 10
    return y


@pytest.mark.parametrize(
    ("kernel", "stride", "dilation", "expected"),
    [(3, 1, 1, (2, 0)), (5, 1, 2, (8, 0)), (3, 2, 1, (1, 1)), (4, 2, 1, (2, 1)), (1, 2, 1, (0, 0))],
)
def test_causal_padding(kernel, stride, dilation, expected):
    assert causal_padding(kernel, stride, dilation) == expected


def test_pad_time_pads_the_requested_axis():
    x = torch.ones(2, 3, 4)
    y = pad_time(x, 2, 1, dim=1)
    assert y.shape == (2, 6, 4)
    assert y[:, :2].abs().sum() == 0 and y[:, -1].abs().sum() == 0 and torch.equal(y[:, 2:5], x)


def test_conv1d_non_causal_is_plain_conv_and_loads_its_weights():
    torch.manual_seed(0)
    plain = nn.Conv1d(3, 4, 5, padding=2)
    ours = CausalConv1d(3, 4, 5, padding=2, causal=False)
    ours.load_state_dict(plain.state_dict(), strict=True)
    x = torch.randn(2, 3, 11)
    torch.testing.assert_close(ours(x), plain(x))
    ours.causal = True
    assert ours(x).shape == plain(x).shape
    assert not torch.allclose(ours(x), plain(x))


@pytest.mark.parametrize("t", [0, 5, 9])
def test_conv1d_causal_ignores_future(t):
    torch.manual_seed(0)
    conv = CausalConv1d(2, 3, 3, padding=1, dilation=2, groups=1)
    x = torch.randn(1, 2, 12)
    y, y2 = conv(x), conv(perturb_after(x, t, dim=2))
    torch.testing.assert_close(y2[..., : t + 1], y[..., : t + 1], atol=0, rtol=0)
    assert (y2[..., t + 1 :] - y[..., t + 1 :]).abs().max() > 1e-3


def test_strided_conv2d_output_sees_only_its_own_block():
    torch.manual_seed(0)
    conv = CausalConv2d(1, 2, 3, stride=2, padding=1)  # time is the last axis
    x = torch.randn(1, 1, 6, 12)
    y = conv(x)
    assert y.shape == (1, 2, 3, 6)
    for j in range(5):
        y2 = conv(perturb_after(x, 2 * j + 1, dim=3))
        torch.testing.assert_close(y2[..., : j + 1], y[..., : j + 1], atol=0, rtol=0)
        assert (y2[..., j + 1 :] - y[..., j + 1 :]).abs().max() > 1e-3


def test_conv3d_time_axis_is_causal_and_space_stays_centred():
    torch.manual_seed(0)
    conv = CausalConv3d(1, 2, (5, 3, 3), padding=(2, 1, 1))
    plain = nn.Conv3d(1, 2, (5, 3, 3), padding=(2, 1, 1))
    plain.load_state_dict(conv.state_dict())
    x = torch.randn(1, 1, 8, 6, 6)
    y = conv(x)
    assert y.shape == plain(x).shape
    torch.testing.assert_close(conv(perturb_after(x, 3, dim=2))[:, :, :4], y[:, :, :4], atol=0, rtol=0)
    # Delayed by the kernel's look-ahead, the causal output is the centred one.
    torch.testing.assert_close(y[:, :, 4:], plain(x)[:, :, 2:6], atol=1e-6, rtol=0)


def test_causal_conv_rejects_string_padding():
    with pytest.raises(ValueError, match="integer zero padding"):
        CausalConv1d(1, 1, 3, padding="same")


def test_cumulative_mean():
    x = torch.randn(2, 3, 7)
    expected = torch.stack([x[..., : t + 1].mean(-1) for t in range(7)], dim=-1)
    torch.testing.assert_close(cumulative_mean(x, dim=-1), expected)


def test_global_layer_norm_matches_conv_tasnet_and_causal_uses_the_past_only():
    torch.manual_seed(0)
    norm = GlobalLayerNorm(4, causal=False)
    with torch.no_grad():
        norm.gamma.normal_()
        norm.beta.normal_()
    x = torch.randn(2, 4, 9) * 3 + 1
    mean = x.mean(dim=(1, 2), keepdim=True)
    var = ((x - mean) ** 2).mean(dim=(1, 2), keepdim=True)
    torch.testing.assert_close(norm(x), norm.gamma * (x - mean) / torch.sqrt(var + 1e-8) + norm.beta)
    norm.causal = False
    prefix_last = torch.stack([norm(x[..., : t + 1])[..., -1] for t in range(9)], dim=-1)
    norm.causal = True
    torch.testing.assert_close(norm(x), prefix_last, atol=1e-5, rtol=1e-5)


def test_attention_mask_blocks_future_keys():
    torch.manual_seed(0)
    attention = nn.MultiheadAttention(8, 2, batch_first=True).eval()
    x = torch.randn(1, 10, 8)
    mask = causal_attention_mask(10)
    y = attention(x, x, x, attn_mask=mask)[0]
    y2 = attention(x, perturb_after(x, 4, 1), perturb_after(x, 4, 1), attn_mask=mask)[0]
    torch.testing.assert_close(y2[:, :5], y[:, :5], atol=1e-6, rtol=0)
    additive = causal_attention_mask(10, dtype=torch.float32)
    torch.testing.assert_close(attention(x, x, x, attn_mask=additive)[0], y)


def test_attention_mask_context_limit():
    mask = causal_attention_mask(6, max_context=2)
    allowed = [set(torch.nonzero(~mask[i]).flatten().tolist()) for i in range(6)]
    assert allowed == [{0}, {0, 1}, {0, 1, 2}, {1, 2, 3}, {2, 3, 4}, {3, 4, 5}]


def test_set_causal_switches_every_block():
    model = nn.Sequential(CausalConv1d(2, 2, 3, padding=1), GlobalLayerNorm(2), CausalConv2d(2, 2, 3))
    set_causal(model, False)
    assert [m.causal for m in model] == [False, False, False]
    set_causal(model, True)
    assert [m.causal for m in model] == [True, True, True]


# ---------------------------------------------------------------- bounded and incremental


def test_windowed_mean_and_max_see_the_last_window_only():
    x = torch.randn(2, 3, 40) * 100 + 1000  # large offset: float64 sums keep windows exact
    expected = torch.stack([x[..., max(0, t - 4) : t + 1].mean(-1) for t in range(40)], dim=-1)
    torch.testing.assert_close(cumulative_mean(x, dim=-1, window=5), expected)
    peaks = torch.stack([x[0, :, max(0, t - 4) : t + 1].amax(-1) for t in range(40)], dim=-1)
    torch.testing.assert_close(running_max(x[0], window=5), peaks, rtol=0, atol=0)
    torch.testing.assert_close(running_max(x[0]), x[0].cummax(-1).values)


def test_bounded_layer_norm_uses_the_last_window_of_frames():
    torch.manual_seed(0)
    norm = GlobalLayerNorm(4, causal=True, rate=2)
    set_context_frames(norm, 3)  # 3 video frames = 6 frames of this layer
    x = torch.randn(1, 4, 20)
    with torch.no_grad():
        out = norm(x)
        for t in range(20):
            window = x[..., max(0, t - 5) : t + 1]
            mean = window.mean(dim=(1, 2), keepdim=True)
            var = window.pow(2).mean(dim=(1, 2), keepdim=True) - mean.pow(2)
            expected = norm.gamma[..., 0] * (x[..., t] - mean[..., 0]) / torch.sqrt(var[..., 0] + 1e-8) + norm.beta[..., 0]
            torch.testing.assert_close(out[..., t], expected, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(in_chunks(norm, x, [1, 3, 1, 7, 8]), out, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("conv", "shape", "dim", "sizes"),
    [
        (CausalConv1d(3, 4, 5, padding=2), (2, 3, 24), -1, [1, 1, 5, 17]),
        (CausalConv1d(3, 4, 10, stride=5, padding=3), (1, 3, 40), -1, [5, 10, 25]),
        (CausalConv2d(2, 3, 3, stride=2, padding=1), (1, 2, 5, 16), -1, [2, 4, 10]),
        (CausalConv3d(1, 2, (5, 3, 3), padding=(2, 1, 1)), (1, 1, 9, 6, 6), 2, [1, 2, 6]),
    ],
)
def test_causal_convolutions_stream_chunk_by_chunk(conv, shape, dim, sizes):
    torch.manual_seed(0)
    x = torch.randn(*shape)
    with torch.no_grad():
        offline = conv(x)
    torch.testing.assert_close(in_chunks(conv, x, sizes, dim), offline, atol=1e-5, rtol=0)


def test_streamed_strided_convolution_needs_whole_stride_blocks():
    conv = CausalConv1d(1, 1, 4, stride=2, padding=1)
    with pytest.raises(ValueError, match="whole stride blocks of 2"):
        conv(torch.zeros(1, 1, 3), StepState())


def test_attention_mask_bounds_context_and_aligns_queries_to_their_key_frames():
    # two queries per key frame (50 Hz over 25 Hz): query q belongs to key frame 2 + q // 2
    allowed = attention_mask(2 + torch.arange(4) // 2, 4, context=2)
    assert allowed.tolist() == [[False, True, True, False], [False, True, True, False],
                                [False, False, True, True], [False, False, True, True]]
    slopes = torch.tensor([0.5])
    bias = attention_mask(torch.arange(3), 3, context=2, slopes=slopes)[0]
    assert bias[2, 1] == -0.5 and bias[2, 2] == 0 and bias[2, 0] == float("-inf")
    both_ways = attention_mask(torch.arange(3), 3, context=2, causal=False)
    assert both_ways[0, 1] and not both_ways[0, 2]


def test_cached_attention_keeps_only_the_context_and_equals_the_full_pass():
    torch.manual_seed(0)
    q, k, v = (torch.randn(1, 2, 30, 8) for _ in range(3))
    offline = cached_attention(None, "attn", q, k, v, context=6)
    state, outputs = {}, []
    for start, size in ((0, 1), (1, 4), (5, 1), (6, 24)):
        part = slice(start, start + size)
        carry = StepState(state)
        outputs.append(cached_attention(carry, "attn", q[:, :, part], k[:, :, part], v[:, :, part], context=6))
        state = carry.result()
        assert state["attn.k"].shape[2] == min(start + size, 5)  # the KV cache: the last context − 1 frames
    torch.testing.assert_close(torch.cat(outputs, 2), offline, atol=1e-6, rtol=0)


def test_kv_cache_appends_in_place_and_a_branch_from_the_same_state_gets_its_own_copy():
    """The KV cache is a view of a buffer with room: the next step writes behind it (no copy
    of the cache), a second step from the same state (a branch) copies, and neither changes
    the state passed in or the other branch, across the buffer's refills (context 6, 30 steps)."""
    torch.manual_seed(0)
    q, k, v, other = (torch.randn(1, 2, 40, 8) for _ in range(4))
    branched = torch.cat([k[:, :, :10], other[:, :, 10:]], 2)

    def step(state, start, size, keys):
        carry = StepState(state)
        part = slice(start, start + size)
        return cached_attention(carry, "attn", q[:, :, part], keys[:, :, part], v[:, :, part], context=6), carry.result()

    with torch.inference_mode():
        _, state = step({}, 0, 10, k)
        before = {name: value.clone() for name, value in state.items()}
        first, first_state = step(state, 10, 1, k)
        second, second_state = step(state, 10, 1, other)
        assert all(torch.equal(state[name], before[name]) for name in before)
        assert first_state["attn.k"].untyped_storage().data_ptr() == state["attn.k"].untyped_storage().data_ptr()
        assert second_state["attn.k"].untyped_storage().data_ptr() != state["attn.k"].untyped_storage().data_ptr()
        outputs = {"first": [first], "second": [second]}
        states = {"first": first_state, "second": second_state}
        for t in range(11, 40):  # the branches in turn, one frame each
            for name, keys in (("first", k), ("second", branched)):
                out, states[name] = step(states[name], t, 1, keys)
                outputs[name].append(out)
    for name, keys in (("first", k), ("second", branched)):
        offline = cached_attention(None, "attn", q, keys, v, context=6)[:, :, 10:]
        torch.testing.assert_close(torch.cat(outputs[name], 2), offline, atol=1e-6, rtol=0)
        assert states[name]["attn.k"].shape[2] == 5


def test_unbounded_layers_refuse_to_stream_and_streams_are_independent():
    with pytest.raises(ValueError, match="norm has no context limit"):
        with_history(StepState(), "norm", torch.zeros(1, 2, 1), dim=-1, keep=None)
    conv = CausalConv1d(1, 1, 3, padding=1)
    name_state_layers(conv)
    x = torch.randn(1, 1, 6)
    with torch.no_grad():
        first = StepState()
        conv(x[..., :3], first)
        fresh = conv(x[..., 3:], StepState())  # a new stream starts from zeros, not from `first`
        continued = conv(x[..., 3:], StepState(first.result()))
        torch.testing.assert_close(continued, conv(x)[..., 3:])
        torch.testing.assert_close(fresh, conv(x[..., 3:]))


def test_a_step_is_a_pure_function_of_inputs_and_state():
    """No ambient state: the same (inputs, state) give the same outputs and state, the state
    passed in is left as it was, and a padded tail has its fixed shape from the first step."""
    torch.manual_seed(0)
    norm, conv = GlobalLayerNorm(2, causal=True), CausalConv1d(2, 2, 3, padding=1)
    set_context_frames(norm, 4)
    layers = nn.ModuleDict({"norm": norm, "conv": conv})
    name_state_layers(layers)
    x = torch.randn(1, 2, 9)

    def step(chunk, state):
        carry = StepState(state)
        out = norm(conv(chunk, carry), carry)
        return out, carry.result()

    with torch.no_grad():
        _, state = step(x[..., :5], {})
        assert state["conv"].shape == (1, 2, 2)  # kernel − 1 frames
        assert step(x[..., :1], {})[1]["conv"].shape == (1, 2, 2)  # from the first step on
        before = {key: value.clone() for key, value in state.items()}
        first, first_state = step(x[..., 5:], state)
        second, second_state = step(x[..., 5:], state)
    assert set(state) == set(before) and all(torch.equal(state[k], before[k]) for k in before)
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    assert all(torch.equal(first_state[k], second_state[k]) for k in first_state)
    with torch.no_grad():
        torch.testing.assert_close(torch.cat([step(x[..., :5], {})[0], first], -1), norm(conv(x)), atol=1e-6, rtol=0)
