"""CPU speed-ups of the backbones that leave their results unchanged (up to float rounding).

- :class:`ChannelsLastMaxPool3d`: ``nn.MaxPool3d`` that pools a channels-last copy of its
  input; the same values, about 13× faster on one CPU thread for the 3D stems' 64-channel
  56×56 maps (oneDNN's channels-last pooling), and the output is contiguous again.
- :func:`fold_batchnorms`: folds eval-mode BatchNorms into the convolutions right before
  them (inference only: the BatchNorm modules become ``nn.Identity``), one pass less
  over each feature map.

The convolutions' own speed on a CPU is the exported engines' job (:mod:`vapmodel.engine`:
the visual frontend through ONNX Runtime, fp32 or int8), not torch-private kernels.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["ChannelsLastMaxPool3d", "fold_batchnorms"]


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


def _replace(module: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    setattr(module.get_submodule(parent_name), child, new)
