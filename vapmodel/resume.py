"""Exact resume: resume points written safely, with the random states a run depends on.

A run killed at any point (kill -9, power loss) continues with ``vapmodel train --resume``
from its last resume point and ends with the weights of an uninterrupted run:

- resume points: ``checkpoints/last.ckpt``, written at the end of every epoch and every
  ``train.checkpoint_every_n_steps`` optimizer steps, under a temporary name that is
  renamed once complete, so a kill while writing leaves the previous point intact;
- random states: the global generators of python, numpy and torch (CPU and every CUDA
  device), saved in the checkpoint and put back just before the first resumed step (the
  model's dropout draws from them). The loaders draw their worker seeds from generators of
  their own, and every loader worker reseeds itself from (seed, epoch, slot) at each pass
  (:mod:`vapmodel.data`), so nothing else needs restoring;
- data position: the training stream's epoch and the batches of it already trained on
  follow from the trainer's step count (``trainer.global_step``), so the resumed epoch
  skips exactly those batches, in the loader order of the uninterrupted run
  (:class:`vapmodel.data.EpochDataLoader`).
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Checkpoint

from vapmodel.runs import partial_checkpoint


def random_states() -> dict[str, Any]:
    """The global random generators' states, as tensors and plain values (``weights_only`` loads them)."""
    name, keys, position, has_gauss, gauss = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": (name, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, gauss),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_random_states(states: dict[str, Any]) -> None:
    """Put back what :func:`random_states` saved (CUDA states only where the devices are the same)."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, position, has_gauss, gauss = states["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), position, has_gauss, gauss))
    torch.set_rng_state(states["torch"])
    if states["cuda"] and torch.cuda.is_available() and len(states["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(states["cuda"])


class ResumePoint(Checkpoint):
    """Writes the run's resume point (``last.ckpt``) atomically at the end of every epoch (its
    validation included) and every ``every_n_steps`` steps, and carries the random states in it.

    A :class:`~lightning.pytorch.callbacks.Checkpoint`, so Lightning calls it after every
    other callback (the best-checkpoint bookkeeping and early stopping are saved up to date).
    No step point is written at an epoch's last step: the epoch's own point follows.
    """

    def __init__(self, path: Path, every_n_steps: int = 0) -> None:
        self.path = Path(path)
        self.every_n_steps = every_n_steps
        self._pending: dict[str, Any] | None = None  # random states of a resumed run, set before its first step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs, batch, batch_idx: int) -> None:
        step = trainer.global_step
        if self.every_n_steps and step % self.every_n_steps == 0 and step % trainer.num_training_batches:
            self.save(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.save(trainer)  # after the epoch's validation and early-stopping check

    def save(self, trainer: L.Trainer) -> None:
        """The trainer's checkpoint under a temporary name, flushed to disk, then renamed."""
        partial = partial_checkpoint(self.path)
        trainer.save_checkpoint(partial)  # every rank takes part; rank 0 writes
        if trainer.is_global_zero:
            with open(partial, "rb") as handle:
                os.fsync(handle.fileno())
            os.replace(partial, self.path)

    def state_dict(self) -> dict[str, Any]:
        return {"random": random_states()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._pending = state["random"]

    def on_train_batch_start(self, trainer: L.Trainer, module: L.LightningModule, batch, batch_idx: int) -> None:
        if self._pending is not None:  # after Lightning's restore, which may draw numbers of its own
            set_random_states(self._pending)
            self._pending = None

