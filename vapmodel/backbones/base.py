"""The interface every per-speaker audio-visual backbone implements.

A backbone turns one speaker's audio and face crops into embeddings at the model frame
rate. MM-VAP runs the same (shared) backbone once per speaker. Inputs follow the shard
format: 16 kHz float audio in [-1, 1] with exactly ``samples_per_frame`` samples per
video frame, and 112×112 grayscale faces in 0–255 at 25 fps.
"""

from __future__ import annotations

from torch import Tensor, nn

SAMPLE_RATE = 16_000
VIDEO_FPS = 25
SAMPLES_PER_FRAME = SAMPLE_RATE // VIDEO_FPS  # 640


class Backbone(nn.Module):
    """Per-speaker encoder: ``(audio (B, 640·T), faces (B, T, 112, 112)) -> (B, T, dim)``.

    Subclasses implement :meth:`features` (the frozen, deterministic input transform:
    MFCC, log-mel, mouth crops; safe to cache) and :meth:`encode` (the learnable part).
    ``causal`` means no output at frame t depends on inputs after frame t.
    """

    dim: int = 256
    frame_hz: int = VIDEO_FPS
    causal: bool = True
    # Regular expressions matched (re.match, from the start) against module names: the
    # layers LoRA adapts (see vapmodel.lora), and the default rank/alpha for this backbone.
    lora_targets: tuple[str, ...] = ()
    lora_r: int = 16
    lora_alpha: int = 16
    # Sub-modules added around the pretrained parts (fusion, projections): fully trainable
    # under LoRA, where everything else is frozen.
    new_modules: tuple[str, ...] = ()
    # Keep BatchNorm layers in eval mode while training: batch statistics would mix
    # samples and frames (future ones included, breaking causality), and the pretrained
    # running statistics are what the weights expect.
    freeze_batchnorm: bool = True

    def features(self, audio: Tensor, faces: Tensor) -> dict[str, Tensor]:
        """Input features for :meth:`encode` from raw audio and faces (no learnable weights)."""
        raise NotImplementedError

    def encode(self, **features: Tensor) -> Tensor:
        """Embeddings (B, T, dim) from the output of :meth:`features`."""
        raise NotImplementedError

    def forward(self, audio: Tensor, faces: Tensor) -> Tensor:
        return self.encode(**self.features(audio, faces))

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        if self.freeze_batchnorm:
            keep_batchnorm_frozen(self)
        return self


def keep_batchnorm_frozen(module: nn.Module) -> None:
    """Put every BatchNorm under ``module`` in eval mode: running statistics, no updates."""
    for sub in module.modules():
        if isinstance(sub, nn.modules.batchnorm._BatchNorm):
            sub.eval()
