"""Training with Lightning: data selection, the LightningModule, run directories, resume.

A run directory holds::

    RUN/config.yaml          the resolved config (rebuilds the model without the original file)
    RUN/run.json             shards, fold, selection, sessions, causal flag, tool versions
    RUN/best.safetensors     weights with the lowest validation loss
    RUN/last.safetensors     weights after the latest validation
    RUN/checkpoints/*.ckpt   Lightning state (optimizer, schedule, loops) for --resume
    RUN/train_done.json      written when training finished (epochs, steps, best validation loss)
    RUN/logs/                CSV and TensorBoard logs (one version_N per start or resume)

DDP: run the same command under ``torchrun --nproc_per_node N``; every rank reads its
own share of the shards and yields the same number of batches (see vapmodel.data).
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
import yaml
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.strategies import DDPStrategy
from safetensors.torch import load_model, save_model

from vapdata.index import IndexEntry, read_index
from vapdata.splits import load_splits, sessions_for
from vapmodel.backbones.base import Backbone
from vapmodel.config import Config
from vapmodel.data import (
    WindowSpec,
    WindowStream,
    count_windows,
    layout_from_build_config,
    make_loader,
)
from vapmodel.evaluate import EVENT_TYPES, collect_samples, metric_report, predict_sessions
from vapmodel.model import MMVAP, build_model, compute_losses, count_parameters

RUN_FILES = ("config.yaml", "run.json")
DONE_FILE = "train_done.json"  # written when training finished (cv uses it to resume fold by fold)


class SelectionError(ValueError):
    """The split/fold/corpus/language selection is empty or the shards lack what it needs."""


def select_sessions(
    shards_dir: Path, split: str, fold: int, corpora: list[str] = (), languages: list[str] = ()
) -> list[IndexEntry]:
    """Index entries of ``split`` in ``fold`` of ``splits.json``, kept to the corpora and languages."""
    ids = set(sessions_for(load_splits(shards_dir), split, fold))
    entries = [
        e for e in read_index(shards_dir)
        if e.id in ids and (not corpora or e.corpus in corpora) and (not languages or e.language in languages)
    ]
    return sorted(entries, key=lambda e: e.id)


def shard_urls(shards_dir: Path, entries: list[IndexEntry]) -> list[str]:
    return [str(Path(shards_dir) / shard.name) for e in entries for shard in e.shards]


def tool_versions() -> dict[str, str]:
    """Versions of this toolkit and the libraries a checkpoint depends on."""
    import lightning
    import peft

    from vapdata import __version__

    return {
        "mmvap": __version__, "torch": torch.__version__, "lightning": lightning.__version__,
        "peft": peft.__version__, "python": platform.python_version(),
    }


@dataclass
class RunData:
    """What one training run reads: the spec, and the train/validation sessions and shards."""

    shards_dir: Path
    spec: WindowSpec
    train: list[IndexEntry]
    val: list[IndexEntry]

    @classmethod
    def from_config(cls, shards_dir: Path, config: Config) -> RunData:
        d = config.data
        train = select_sessions(shards_dir, "train", d.fold, d.corpora, d.languages)
        val = select_sessions(shards_dir, "val", d.fold, d.corpora, d.languages)
        for name, entries in (("training", train), ("validation", val)):
            if not entries:
                raise SelectionError(
                    f"no {name} sessions in fold {d.fold} for corpora {d.corpora or 'all'} and "
                    f"languages {d.languages or 'all'}; check splits.json (`vapdata splits`) and the selection"
                )
        spec = WindowSpec.from_config(d, layout_from_build_config(shards_dir))
        return cls(Path(shards_dir), spec, train, val)

    def n_train_windows(self) -> int:
        return sum(count_windows(e.n_frames, self.spec) for e in self.train)


class VAPModule(L.LightningModule):
    """MM-VAP training and validation on window batches; session-level event metrics on validation."""

    def __init__(self, config: Config, model: MMVAP, data: RunData | None = None) -> None:
        super().__init__()
        self.config = config
        self.model = model
        self.data = data
        self.start_epoch = 0  # set on resume: the loader is built before Lightning restores its epoch

    # ----------------------------------------------------------------- data
    def batches_per_rank(self) -> int:
        world = self.trainer.world_size if self._trainer is not None else 1
        n = max(1, self.data.n_train_windows() // (world * self.config.data.batch_size))
        cap = self.config.train.max_steps_per_epoch
        return min(n, cap) if cap else n

    def train_dataloader(self):
        d = self.config.data
        stream = WindowStream(
            shard_urls(self.data.shards_dir, self.data.train), self.data.spec, d.batch_size,
            features_fn=self.model.input_features, batches_per_rank=self.batches_per_rank(),
            seed=self.config.train.seed, swap_prob=d.swap_prob, shuffle_size=d.shuffle_buffer,
        )
        return make_loader(stream, d.num_workers, epoch_fn=lambda: max(self.current_epoch, self.start_epoch))

    def val_dataloader(self):
        d = self.config.data
        stream = WindowStream(
            shard_urls(self.data.shards_dir, self.data.val), self.data.spec, d.batch_size,
            features_fn=self.model.input_features, split_ranks=False,
        )
        return make_loader(stream, d.num_workers)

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
        """Weighted F1 and balanced accuracy per event type on the validation sessions (0.5)."""
        spec = self.data.spec
        outputs = predict_sessions(
            self.model, self.data.shards_dir, self.data.val, spec.context_frames,
            eval_step_frames(self.config), self.config.eval.batch_size, progress=False,
        )
        report = metric_report(collect_samples(outputs, spec.frame_hz))
        scores = {}
        for name in EVENT_TYPES:
            for metric in ("f1", "balanced_accuracy"):
                value = report[name][metric]
                scores[f"val/{name}_{metric}"] = float("nan") if value is None else float(value)
        return scores

    # ----------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        t = self.config.train
        params = [p for p in self.model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = int(t.warmup_frac * total)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: linear_schedule(step, warmup, total))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


def linear_schedule(step: int, warmup: int, total: int) -> float:
    """Learning-rate factor: linear warm-up to 1 over ``warmup`` steps, then linear decay to 0."""
    if step < warmup:
        return (step + 1) / warmup
    return max(0.0, (total - step) / max(1, total - warmup))


def eval_step_frames(config: Config) -> int:
    return max(1, int(round(config.eval.step_s * config.data.frame_hz)))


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


def save_weights(model: MMVAP, path: Path) -> None:
    """Weights as safetensors, written atomically."""
    tmp = path.with_name(path.name + ".tmp")
    save_model(model, str(tmp), metadata={"causal": str(model.causal)})
    os.replace(tmp, path)


def precision_for(setting: str) -> str:
    """Lightning precision: bf16 where the GPU has it, fp16 on older GPUs, fp32 on CPUs."""
    if setting != "auto":
        return setting
    if not torch.cuda.is_available():
        return "32-true"
    return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"


def device_settings() -> dict[str, Any]:
    """Trainer devices/nodes/strategy; under torchrun the world comes from its environment."""
    if "LOCAL_WORLD_SIZE" in os.environ and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        local = int(os.environ["LOCAL_WORLD_SIZE"])
        # backbones carry heads MM-VAP does not use (TalkNet's ASD heads): let DDP skip them
        strategy = DDPStrategy(find_unused_parameters=True)
        return {"devices": local, "num_nodes": int(os.environ["WORLD_SIZE"]) // local, "strategy": strategy}
    return {"devices": 1, "strategy": "auto"}


def write_run_files(run_dir: Path, config: Config, data: RunData, model: MMVAP) -> None:
    """config.yaml and run.json of a new run."""
    run_dir.mkdir(parents=True, exist_ok=True)
    info = {
        "shards": str(data.shards_dir.resolve()),
        "fold": config.data.fold,
        "selection": {"corpora": config.data.corpora, "languages": config.data.languages},
        "sessions": {"train": [e.id for e in data.train], "val": [e.id for e in data.val]},
        "train_windows": data.n_train_windows(),
        "causal": model.causal,
        "parameters": count_parameters(model),
        "versions": tool_versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _atomic_text(run_dir / "config.yaml", yaml.safe_dump(config.to_dict(), sort_keys=False))
    _atomic_text(run_dir / "run.json", json.dumps(info, indent=2) + "\n")


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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
        ModelCheckpoint(run_dir / "checkpoints", filename="best", monitor="val/loss", save_last=True),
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
    """Train MM-VAP on the shards; ``resume`` continues the run in ``run_dir`` from its last checkpoint."""
    run_dir = Path(run_dir)
    L.seed_everything(config.train.seed, workers=True, verbose=False)
    data = RunData.from_config(shards_dir, config)
    model = build_model(config, backbone)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    if resume and not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt} not found: nothing to resume in {run_dir}")
    if not resume and int(os.environ.get("RANK", "0")) == 0:
        write_run_files(run_dir, config, data, model)
    trainer = make_trainer(run_dir, config, progress, callbacks, **trainer_overrides)
    module = VAPModule(config, model, data)
    if resume:
        module.start_epoch = epochs_done(ckpt)
    trainer.fit(module, ckpt_path=str(ckpt) if resume else None)
    if trainer.is_global_zero:
        done = {"epochs": trainer.current_epoch, "steps": trainer.global_step,
                "best_val_loss": trainer.checkpoint_callback.best_model_score.item()
                if trainer.checkpoint_callback.best_model_score is not None else None,
                "stopped_early": trainer.current_epoch < config.train.epochs}  # fmt: skip
        _atomic_text(run_dir / DONE_FILE, json.dumps(done, indent=2) + "\n")
    return run_dir


def epochs_done(ckpt: Path) -> int:
    """Training epochs a Lightning checkpoint has finished (the epoch a resume starts with)."""
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    return int(state["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"])


def load_run(run_dir: Path, weights: str = "best", backbone: Backbone | None = None) -> tuple[MMVAP, Config, dict]:
    """Model (eval mode), config and run.json of a run directory; ``weights`` best or last."""
    run_dir = Path(run_dir)
    missing = [name for name in (*RUN_FILES, f"{weights}.safetensors") if not (run_dir / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{run_dir} is not a finished run directory: missing {', '.join(missing)}")
    config = Config.from_dict(yaml.safe_load((run_dir / "config.yaml").read_text()))
    model = build_model(config, backbone)
    load_model(model, str(run_dir / f"{weights}.safetensors"), strict=True)
    return model.eval(), config, json.loads((run_dir / "run.json").read_text())
