"""CPU speed-ups of the backbones that leave their results unchanged (up to float rounding).

- :class:`ChannelsLastMaxPool3d`: ``nn.MaxPool3d`` that pools a channels-last copy of its
  input; the same values, about 13× faster on one CPU thread for the 3D stems' 64-channel
  56×56 maps (oneDNN's channels-last pooling), and the output is contiguous again.
- :func:`fold_batchnorms`: folds eval-mode BatchNorms into the convolutions right before
  them (inference only: the BatchNorm modules become ``nn.Identity``), one pass less
  over each feature map.
- :func:`prepack_convolutions`: replaces the plain ``nn.Conv2d`` layers of a CPU float32
  module by :class:`PrepackedConv2d` (inference only), whose weight is reordered once
  into oneDNN's blocked layout instead of at every call: 25–40 % less time for the
  visual ResNet-18's convolutions of one frame on one thread.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import torch
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["ChannelsLastMaxPool3d", "PrepackedConv2d", "fold_batchnorms", "prepack_convolutions"]


class ChannelsLastMaxPool3d(nn.MaxPool3d):
    """``nn.MaxPool3d`` computed in the channels-last layout; input and output (B, C, T, H, W) contiguous."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.contiguous(memory_format=torch.channels_last_3d)).contiguous()


def fold_batchnorms(module: nn.Module, pairs: Iterable[tuple[str, str]]) -> None:
    """Fold each BatchNorm into the convolution before it, in place: ``pairs`` of
    (convolution, BatchNorm) sub-module names, the BatchNorm applied right to the
    convolution's output. The module must be in eval mode (running statistics)."""
    for conv_name, norm_name in pairs:
        conv, norm = module.get_submodule(conv_name), module.get_submodule(norm_name)
        if conv.training or norm.training:
            raise ValueError(f"{conv_name} / {norm_name}: fold BatchNorms in eval mode only")
        _replace(module, conv_name, fuse_conv_bn_eval(conv, norm).requires_grad_(False))
        _replace(module, norm_name, nn.Identity())


class PrepackedConv2d(nn.Module):
    """Inference-only ``nn.Conv2d`` on CPU with its weight reordered once for oneDNN; the
    output is channels-last (the layout the next such convolution is fastest with). The
    packed weight is an opaque oneDNN tensor: the module cannot be deep-copied or saved
    (prepare another copy from the original model instead)."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        self.geometry = (list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups)
        weight = conv.weight.detach()
        # the input size is only a hint for the layout; any batch and picture size runs
        self.packed = torch.ops.mkldnn._reorder_convolution_weight(weight, *self.geometry, [1, conv.in_channels, 1, 1])
        self.bias = None if conv.bias is None else conv.bias.detach()

    def forward(self, x: Tensor) -> Tensor:
        return torch.ops.mkldnn._convolution_pointwise(x, self.packed, self.bias, *self.geometry, "none", [], "")


def prepack_convolutions(module: nn.Module) -> None:
    """Replace every plain zero-padded ``nn.Conv2d`` under ``module`` by a :class:`PrepackedConv2d`,
    in place, when it runs on a CPU in float32 with oneDNN (else leave it)."""
    if not prepacking_works():
        return
    for name, conv in list(module.named_modules()):
        if type(conv) is nn.Conv2d and _prepackable(conv):
            _replace(module, name, PrepackedConv2d(conv))


@functools.cache
def prepacking_works() -> bool:
    """Whether this torch build has oneDNN and its (private) prepacked-convolution ops
    behave as :class:`PrepackedConv2d` expects: checked once on a small convolution, so a
    torch release that changes or drops them falls back to plain ``nn.Conv2d``."""
    if not torch.backends.mkldnn.is_available():
        return False
    conv = nn.Conv2d(3, 4, 3, stride=2, padding=1).eval()
    x = torch.randn(2, 3, 9, 11)
    try:
        with torch.no_grad():
            return bool(torch.allclose(PrepackedConv2d(conv)(x), conv(x), atol=1e-5))
    except (RuntimeError, AttributeError, TypeError):
        return False


def _prepackable(conv: nn.Conv2d) -> bool:
    weight = conv.weight
    return (weight.device.type == "cpu" and weight.dtype == torch.float32 and conv.padding_mode == "zeros"
            and not isinstance(conv.padding, str))


def _replace(module: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    setattr(module.get_submodule(parent_name), child, new)
