"""The interface every per-speaker audio-visual backbone implements.

A backbone turns one speaker's audio and face crops into embeddings at the model frame
rate. MM-VAP runs the same (shared) backbone once per speaker. Inputs follow the shard
format: 16 kHz float audio in [-1, 1] with exactly ``samples_per_frame`` samples per
video frame, and 112×112 grayscale faces in 0–255 at 25 fps.
"""

from __future__ import annotations

from collections.abc import Iterator

from torch import Tensor, nn

from vapdata.constants import FRAME_HZ
from vapmodel.backbone_names import BATCHNORM_MODES

from .streaming import Stateful, StepState


class Backbone(Stateful, nn.Module):
    """Per-speaker encoder: ``(audio (B, 640·T), faces (B, T, 112, 112)) -> (B, T, dim)``.

    Subclasses implement :meth:`features` (the frozen, deterministic input transform:
    MFCC, log-mel, mouth crops; safe to cache) and :meth:`encode` (the learnable part), or,
    with a frontend split, :meth:`trunk_features`, :meth:`frontend_features`,
    :meth:`frontend` and :meth:`trunk`. ``causal`` means no output at frame t depends on
    inputs after frame t. Every computing method takes the step's stream state
    (:class:`~.streaming.StepState`; ``None`` offline, which is the same as an empty state).
    """

    dim: int = 256
    frame_hz: int = FRAME_HZ
    causal: bool = True
    # Regular expressions matched (re.match, from the start) against module names: the
    # layers LoRA adapts (see vapmodel.lora), and the default rank/alpha for this backbone.
    lora_targets: tuple[str, ...] = ()
    lora_r: int = 16
    lora_alpha: int = 16
    # Sub-modules added around the pretrained parts (fusion, projections): fully trainable
    # under LoRA, where everything else is frozen.
    new_modules: tuple[str, ...] = ()
    # How BatchNorm layers behave in training (BATCHNORM_MODES). "frozen": in eval mode,
    # normalising with the running statistics as loaded (pretrained weights expect them),
    # so a training pass stays causal. "batch": torch's usual training mode, for networks
    # trained from scratch, which have no statistics to keep: each training pass normalises
    # with its batch's statistics, which mix the batch's windows and later frames, so
    # training is no longer strictly causal (inference always uses the running statistics
    # and is). Runs record it (training_setting).
    batchnorm: str = "frozen"
    # Whether every layer runs incrementally (vapmodel.backbones.streaming), so that
    # vapmodel.stream.StreamingPredictor can feed it one frame at a time.
    streams: bool = False
    # The pretrained per-frame frontend (vapmodel.frontend, the feature cache): the keys of
    # :meth:`features` it reads (time on axis 1), the frames of past its causal receptive
    # field reaches back, and its sub-module names. Empty: no split, :meth:`encode` only.
    frontend_inputs: tuple[str, ...] = ()
    frontend_lead_frames: int = 0
    frontend_modules: tuple[str, ...] = ()

    def features(self, audio: Tensor, faces: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        """Input features for :meth:`encode` from raw audio and faces (no learnable weights);
        with a frontend split, :meth:`trunk_features` and :meth:`frontend_features` together."""
        if not self.frontend_inputs:
            raise NotImplementedError
        return {**self.trunk_features(audio, faces.shape[1], state), **self.frontend_features(faces)}

    def trunk_features(self, audio: Tensor, n_frames: int, state: StepState | None = None) -> dict[str, Tensor]:
        """The features the trunk reads besides the frontend outputs, from audio (B, 640·T)."""
        raise NotImplementedError

    def frontend_features(self, faces: Tensor) -> dict[str, Tensor]:
        """The frontend's ``frontend_inputs`` (time on axis 1) from faces (B, T, 112, 112)."""
        raise NotImplementedError

    def encode(self, state: StepState | None = None, **features: Tensor) -> Tensor:
        """Embeddings (B, T, dim) from the output of :meth:`features`."""
        raise NotImplementedError

    def frontend(self, state: StepState | None = None, **inputs: Tensor) -> dict[str, Tensor]:
        """Per-frame outputs (B, T, C) of the pretrained frontend from its ``frontend_inputs``."""
        raise NotImplementedError

    def trunk(self, state: StepState | None = None, **features: Tensor) -> Tensor:
        """Embeddings (B, T, dim) from the trunk features plus the :meth:`frontend` outputs;
        ``encode(**f) == trunk(**rest, **frontend(**inputs))``."""
        raise NotImplementedError

    def forward(self, audio: Tensor, faces: Tensor, state: StepState | None = None) -> Tensor:
        return self.encode(**self.features(audio, faces, state), state=state)

    def conv_batchnorm_pairs(self) -> Iterator[tuple[str, str]]:
        """(convolution, BatchNorm applied right to its output) sub-module names, which
        inference may fold into one (:func:`vapmodel.backbones.speed.fold_batchnorms`)."""
        return iter(())

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        if self.batchnorm == "frozen":
            keep_batchnorm_frozen(self)
        return self

    def set_batchnorm(self, mode: str) -> None:
        """Choose how BatchNorm behaves in training: "frozen" or "batch" (see :attr:`batchnorm`)."""
        if mode not in BATCHNORM_MODES:
            raise ValueError(f"batchnorm {mode!r}: choose one of {', '.join(BATCHNORM_MODES)}")
        self.batchnorm = mode
        self.train(self.training)


def keep_batchnorm_frozen(module: nn.Module) -> None:
    """Put every BatchNorm under ``module`` in eval mode: running statistics, no updates."""
    for sub in module.modules():
        if isinstance(sub, nn.modules.batchnorm._BatchNorm):
            sub.eval()
