"""Training with Lightning: the run's data, the LightningModule, the trainer, resume.

The run directory it writes is described in :mod:`vapmodel.runs`.

DDP: run the same command under ``torchrun --nproc_per_node N``; every rank reads its
own share of the shards and yields the same number of batches (see vapmodel.data).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.strategies import DDPStrategy

from vapdata.events import EVENT_TYPES
from vapdata.index import IndexEntry
from vapmodel.backbones.base import Backbone
from vapmodel.cache import CacheInfo, run_cache, window_inputs
from vapmodel.config import Config, require_pretrained_weights
from vapmodel.data import (
    WindowSpec,
    WindowStream,
    count_windows,
    make_loader,
)
from vapmodel.evaluate import metric_report, scored_samples
from vapmodel.model import MMVAP, build_model, compute_losses, count_parameters
from vapmodel.model_folder import write_model_card
from vapmodel.resume import ResumePoint
from vapmodel.runs import (
    DONE_FILE,
    LAST_CHECKPOINT,
    RunInfo,
    SelectionError,
    check_shards,
    resume_checkpoint,
    save_weights,
    select_sessions,
    write_json_file,
    write_run_files,
)


@dataclass
class RunData:
    """What one training run reads: the spec, the train/validation sessions and shards, and
    the feature cache (folder, info) once :func:`train` has checked it (None: none)."""

    shards_dir: Path
    spec: WindowSpec
    train: list[IndexEntry]
    val: list[IndexEntry]
    cache: tuple[Path, CacheInfo] | None = None

    @classmethod
    def from_config(cls, shards_dir: Path, config: Config) -> RunData:
        d = config.data
        check_shards(config, shards_dir)
        train = select_sessions(shards_dir, "train", d.fold, d.corpora, d.languages)
        val = select_sessions(shards_dir, "val", d.fold, d.corpora, d.languages)
        for name, entries in (("training", train), ("validation", val)):
            if not entries:
                raise SelectionError(
                    f"no {name} sessions in fold {d.fold} for corpora {d.corpora or 'all'} and "
                    f"languages {d.languages or 'all'}; check splits.json (`vapdata splits`) and the selection"
                )
        spec = WindowSpec.from_config(d)
        return cls(Path(shards_dir), spec, train, val)

    def n_train_windows(self) -> int:
        return sum(count_windows(e.n_frames, self.spec, e.chunk_layout) for e in self.train)


class VAPModule(L.LightningModule):
    """MM-VAP training and validation on window batches; session-level event metrics on validation."""

    def __init__(self, config: Config, model: MMVAP, data: RunData | None = None) -> None:
        super().__init__()
        self.config = config
        self.model = model
        self.data = data

    # ----------------------------------------------------------------- data
    def batches_per_rank(self) -> int:
        world = self.trainer.world_size if self._trainer is not None else 1
        n = max(1, self.data.n_train_windows() // (world * self.config.data.batch_size))
        cap = self.config.train.max_steps_per_epoch
        return min(n, cap) if cap else n

    def train_dataloader(self):
        d = self.config.data
        stream = WindowStream(
            **self._windows_of(self.data.train), batch_size=d.batch_size, batches_per_rank=self.batches_per_rank(),
            seed=self.config.train.seed, swap_prob=d.swap_prob, shuffle_size=d.shuffle_buffer,
        )
        return make_loader(stream, d.num_workers, position_fn=self.data_position)

    def data_position(self) -> tuple[int, int]:
        """(epoch, batches of it already trained on) from the trainer's step count: where the
        training stream starts, also in a run resumed mid-epoch (vapmodel.resume)."""
        return divmod(self.trainer.global_step, self.batches_per_rank())

    def val_dataloader(self):
        d = self.config.data
        stream = WindowStream(**self._windows_of(self.data.val), batch_size=d.batch_size, split_ranks=False)
        return make_loader(stream, d.num_workers)

    def _windows_of(self, entries: list[IndexEntry]) -> dict[str, Any]:
        """Shards or feature cache, window spec and features of these sessions (vapmodel.cache)."""
        return window_inputs(self.model, self.data.shards_dir, entries, self.data.spec, self.data.cache)

    # ----------------------------------------------------------------- steps
    def _losses(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        output = self.model(batch["features"])
        return compute_losses(output, batch["va"], self.model.codec, self.config.loss)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        losses = self._losses(batch)
        size = len(batch["session"])
        for name, value in losses.items():
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=size)
        return losses["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        losses = self._losses(batch)
        for name, value in losses.items():
            self.log(f"val/{name}", value, prog_bar=name == "loss", batch_size=len(batch["session"]))

    def on_validation_epoch_end(self) -> None:
        if not self.config.train.val_events or self.trainer.sanity_checking or not self.data:
            return
        if self.trainer.is_global_zero:
            for name, value in self.event_scores().items():
                self.log(name, value, rank_zero_only=True)

    def event_scores(self) -> dict[str, float]:
        """Per event type on the validation sessions at 0.5: weighted F1 and balanced accuracy
        of every event, and F1 under the balanced protocol (scored as `vapmodel evaluate` does)."""
        samples = scored_samples(self.model, self.config, self.data.shards_dir, self.data.val, self.data.cache, progress=False)
        report = metric_report(samples)
        scores = {}
        for name in EVENT_TYPES:
            for key, value in (("f1", report[name]["f1"]), ("balanced_accuracy", report[name]["balanced_accuracy"]),
                               ("balanced_f1", report[name]["balanced"]["f1"])):  # fmt: skip
                scores[f"val/{name}_{key}"] = float("nan") if value is None else float(value)
        return scores

    # ----------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        t = self.config.train
        params = [p for p in self.model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay)
        # not trainer.estimated_stepping_batches: it opens the training loader before a resumed
        # run's step count is restored, and the loader's start follows from that count
        total = max(1, t.epochs * self.batches_per_rank())
        warmup = int(t.warmup_frac * total)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: linear_schedule(step, warmup, total))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


def linear_schedule(step: int, warmup: int, total: int) -> float:
    """Learning-rate factor: linear warm-up to 1 over ``warmup`` steps, then linear decay to 0."""
    if step < warmup:
        return (step + 1) / warmup
    return max(0.0, (total - step) / max(1, total - warmup))


class ExportWeights(L.Callback):
    """After each validation, write last.safetensors, and best.safetensors when val/loss improved."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.best = float("inf")

    def on_validation_end(self, trainer: L.Trainer, module: VAPModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        save_weights(module.model, self.run_dir / "last.safetensors")
        loss = trainer.callback_metrics.get("val/loss")
        if loss is not None and float(loss) < self.best:
            self.best = float(loss)
            save_weights(module.model, self.run_dir / "best.safetensors")

    def state_dict(self) -> dict[str, float]:
        return {"best": self.best}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.best = state["best"]


def precision_for(setting: str) -> str:
    """Lightning precision: bf16 where the GPU has it, fp16 on older GPUs, fp32 on CPUs."""
    if setting != "auto":
        return setting
    if not torch.cuda.is_available():
        return "32-true"
    return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"


def device_settings() -> dict[str, Any]:
    """Trainer devices/nodes/strategy; under torchrun or srun the world comes from its environment."""
    world = launcher_world()
    if world is not None:
        local, nodes = world
        # backbones carry heads MM-VAP does not use (TalkNet's ASD heads): let DDP skip them
        strategy = DDPStrategy(find_unused_parameters=True)
        return {"devices": local, "num_nodes": nodes, "strategy": strategy}
    return {"devices": 1, "strategy": "auto"}


def launcher_world() -> tuple[int, int] | None:
    """(processes per node, nodes) that torchrun or Slurm's srun started, None for one process.

    Under srun Lightning's SLURM environment gives each process its rank and requires
    devices and num_nodes to match the allocation (``SLURM_NTASKS_PER_NODE``, e.g. "8(x2)").
    """
    env = os.environ
    if "LOCAL_WORLD_SIZE" in env and int(env.get("WORLD_SIZE", "1")) > 1:
        local = int(env["LOCAL_WORLD_SIZE"])
        return local, int(env["WORLD_SIZE"]) // local
    if int(env.get("SLURM_NTASKS", "1")) > 1 and "SLURM_NTASKS_PER_NODE" in env:
        return int(env["SLURM_NTASKS_PER_NODE"].split("(")[0]), int(env.get("SLURM_NNODES", "1"))
    return None


def run_info(config: Config, data: RunData, model: MMVAP) -> RunInfo:
    """What run.json records about a new run: shards, selection, sessions, model."""
    return RunInfo(
        shards=str(data.shards_dir.resolve()),
        fold=config.data.fold,
        selection={"corpora": list(config.data.corpora), "languages": list(config.data.languages)},
        sessions={"train": [e.id for e in data.train], "val": [e.id for e in data.val]},
        train_windows=data.n_train_windows(),
        causal=model.causal,
        parameters=count_parameters(model),
    )


def make_trainer(
    run_dir: Path, config: Config, progress: bool = True, callbacks: list[L.Callback] = (), **overrides: Any
) -> L.Trainer:
    """The Lightning trainer of a run: checkpoints, early stopping, CSV (+ TensorBoard) logs."""
    t = config.train
    loggers = [CSVLogger(run_dir / "logs", name="csv")]  # version_0, version_1 after a resume
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(run_dir / "logs", name="tensorboard"))
    except ModuleNotFoundError:  # tensorboard is optional
        pass
    callbacks = [
        ModelCheckpoint(run_dir / "checkpoints", filename="best", monitor="val/loss"),
        ResumePoint(run_dir / LAST_CHECKPOINT, t.checkpoint_every_n_steps),
        EarlyStopping(monitor="val/loss", patience=t.patience),
        ExportWeights(run_dir),
        *callbacks,
    ]
    if progress:
        callbacks.append(TQDMProgressBar())
    settings = dict(
        max_epochs=t.epochs, gradient_clip_val=t.grad_clip or None, precision=precision_for(t.precision),
        logger=loggers, callbacks=callbacks, log_every_n_steps=t.log_every_n_steps,
        enable_progress_bar=progress, enable_model_summary=False, default_root_dir=run_dir,
        num_sanity_val_steps=0, deterministic=False, **device_settings(),
    )
    settings.update(overrides)
    return L.Trainer(**settings)


def train(
    config: Config, shards_dir: Path, run_dir: Path, backbone: Backbone | None = None,
    resume: bool = False, progress: bool = True, callbacks: list[L.Callback] = (), **trainer_overrides: Any,
) -> Path:
    """Train MM-VAP on the shards; ``resume`` continues the run in ``run_dir`` from its last
    resume point (exactly: vapmodel.resume), or starts it again if it stopped before its first."""
    run_dir = Path(run_dir)
    if backbone is None:
        require_pretrained_weights(config)
    L.seed_everything(config.train.seed, workers=True, verbose=False)
    data = RunData.from_config(shards_dir, config)
    model = build_model(config, backbone)
    data.cache = run_cache(model, config, [*data.train, *data.val])  # a feature cache that does not fit stops here
    ckpt = resume_checkpoint(run_dir) if resume else None
    if ckpt is None and int(os.environ.get("RANK", "0")) == 0:
        write_run_files(run_dir, config, run_info(config, data, model), shards_dir)
    trainer = make_trainer(run_dir, config, progress, callbacks, **trainer_overrides)
    module = VAPModule(config, model, data)
    with warnings.catch_warnings():
        # the training stream starts where the step count says (VAPModule.data_position)
        warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch ended")
        # eval mode in training is on purpose: BatchNorms (Backbone.batchnorm), frozen backbones
        warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode")
        # weights_only: a checkpoint planted in the run directory cannot run code on resume
        trainer.fit(module, ckpt_path=str(ckpt) if ckpt else None, weights_only=True)
    if trainer.is_global_zero:
        done = {"epochs": trainer.current_epoch, "steps": trainer.global_step,
                "best_val_loss": trainer.checkpoint_callback.best_model_score.item()
                if trainer.checkpoint_callback.best_model_score is not None else None,
                "stopped_early": trainer.current_epoch < config.train.epochs}  # fmt: skip
        write_json_file(run_dir / DONE_FILE, done)
        write_model_card(run_dir)  # RUN/README.md: what the model is, its limits and licence, how to run it
    return run_dir

