"""Fault injection on training: runs killed with SIGKILL resume exactly, dead run folders restart.

A training process is started in a subprocess and kills itself with SIGKILL (no cleanup,
no atexit, like ``kill -9`` or a power cut) at a chosen point; ``vapmodel train --resume``
must then end with the weights of an uninterrupted run (docs/reliability.md, "Killed
training runs"). The tiny TalkNet has dropout, two loader workers and a shuffle buffer, so
random states, worker order and data position all matter.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import OVERRIDES, write_split_shards
from safetensors.torch import load_file

from vapmodel.cli import main
from vapmodel.config import load_config
from vapmodel.data import make_loader
from vapmodel.model import build_model
from vapmodel.train import RunData, VAPModule, train

SESSIONS = {"synth/s0": (25 * 8, "en"), "synth/s1": (25 * 7, "fr"), "synth/s2": (25 * 7, "en"),
            "synth/s3": (25 * 6, "fr"), "synth/s4": (25 * 6, "en")}  # fmt: skip
# 2 epochs of 3 steps, a resume point after every step, 2 loader workers
RUN = [*OVERRIDES, "data.num_workers=2", "data.stride_s=1.0", "train.checkpoint_every_n_steps=1",
       "train.val_events=false"]  # fmt: skip

# The killed run: a real process that SIGKILLs itself when the trainer reaches (hook, step).
KILLED_RUN = """
import logging, os, signal, sys
import lightning as L, torch
torch.set_num_threads(1)
logging.basicConfig(level=logging.INFO)
from vapmodel.config import load_config
from vapmodel.train import train

shards, out, resume, hook, step, *overrides = sys.argv[1:]

class KillAt(L.Callback):
    def kill(self, trainer, name):
        if name == hook and trainer.global_step == int(step):
            os.kill(os.getpid(), signal.SIGKILL)
    def on_train_batch_end(self, trainer, *args):
        self.kill(trainer, "step")
    def on_validation_batch_end(self, trainer, *args):
        self.kill(trainer, "validation")

train(load_config("tiny", overrides), shards, out, progress=False, callbacks=[KillAt()], resume=resume == "resume")
"""


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_split_shards(tmp_path_factory.mktemp("shards"), SESSIONS, n_folds=2)


@pytest.fixture(scope="module")
def uninterrupted(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train(load_config("tiny", RUN), shards, tmp_path_factory.mktemp("straight") / "run", progress=False)


def killed_run(shards: Path, out: Path, hook: str, step: int, resume: bool = False) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = [str(shards), str(out), "resume" if resume else "new", hook, str(step), *RUN]
    done = subprocess.run([sys.executable, "-c", KILLED_RUN, *args], env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == -9, done.stderr[-2000:]
    return done.stderr


def resume(out: Path, capsys: pytest.CaptureFixture) -> str:
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0, capsys.readouterr().err
    return capsys.readouterr().err


def assert_same_weights(run: Path, reference: Path) -> None:
    for name in ("last.safetensors", "best.safetensors"):
        got, expected = load_file(run / name), load_file(reference / name)
        assert got.keys() == expected.keys()
        worst = max(float((got[k] - expected[k]).abs().max()) for k in expected)
        assert worst <= 1e-6, f"{name}: {worst}"
    done, expected = (json.loads((r / "train_done.json").read_text()) for r in (run, reference))
    assert done == expected


def test_a_run_killed_three_times_resumes_to_the_uninterrupted_weights(
    shards: Path, uninterrupted: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    ckpt = out / "checkpoints" / "last.ckpt"
    # mid-epoch: back to the point after step 1, one batch of the epoch skipped (the other worker answers first)
    killed_run(shards, out, "step", 2)
    # in the first validation: back to step 2, the epoch's last step and the validation replayed
    assert "resuming at step 1" in killed_run(shards, out, "validation", 3, resume=True)
    # mid-epoch after a validation point, with a resume point cut short by the kill
    assert "resuming at step 2" in killed_run(shards, out, "step", 5, resume=True)
    assert not (out / "train_done.json").exists()
    partial = ckpt.with_name("last.ckpt.partial")
    partial.write_bytes(ckpt.read_bytes()[:1000])
    messages = resume(out, capsys)
    assert "resuming at step 4" in messages and not partial.exists()
    assert_same_weights(out, uninterrupted)


def test_a_run_killed_before_its_first_checkpoint_starts_again(
    shards: Path, uninterrupted: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    killed_run(shards, out, "step", 1)  # after the first step, before its resume point
    assert (out / "config.yaml").is_file() and not (out / "checkpoints" / "last.ckpt").exists()

    fresh = ["train", "--shards", str(shards), "--config", "tiny", "--out", str(out), "--no-progress",
             *[f"--set={o}" for o in RUN]]  # fmt: skip
    assert main(fresh) == 2
    error = capsys.readouterr().err
    assert f"continue it with --resume {out}" in error and "starts again from the beginning" in error
    assert error.count("\n") == 1

    messages = resume(out, capsys)
    assert "has no checkpoint yet" in messages and "starting the run again from the beginning" in messages
    assert_same_weights(out, uninterrupted)


def test_a_damaged_resume_point_says_how_to_go_on(uninterrupted: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    shutil.copytree(uninterrupted, out)
    (out / "train_done.json").unlink()
    ckpt = out / "checkpoints" / "last.ckpt"
    ckpt.write_bytes(ckpt.read_bytes()[:5000])
    assert main(["train", "--resume", str(out), "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert "last.ckpt is not a Lightning checkpoint" in error and "delete it" in error and error.count("\n") == 1
    ckpt.unlink()
    assert "starting the run again" in resume(out, capsys)
    assert_same_weights(out, uninterrupted)


@pytest.mark.parametrize("workers", [0, 2])
def test_a_resumed_epoch_gives_the_remaining_batches_of_the_uninterrupted_one(shards: Path, workers: int) -> None:
    config = load_config("tiny", [*RUN, "train.max_steps_per_epoch=5"])
    module = VAPModule(config, build_model(config), RunData.from_config(shards, config))
    stream = module.train_dataloader().dataset

    def batches(epoch: int, skip: int) -> list[list[tuple[str, float]]]:
        loader = make_loader(stream, workers, position_fn=lambda: (epoch, skip))
        return [[(s, float(t)) for s, t in zip(b["session"], b["start_s"])] for b in loader]

    whole = batches(1, 0)
    assert len(whole) == 5 and whole != batches(0, 0)
    for skip in (1, 2, 3):
        assert batches(1, skip) == whole[skip:]
