"""Training: a small batch is overfitted, runs write their files, resume gives the same state."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from helpers import OVERRIDES, FrameConvBackbone, write_split_shards
from safetensors.torch import load_file

from vapdata.shards import session_shards
from vapmodel.config import load_config
from vapmodel.data import WindowStream
from vapmodel.model import build_model, compute_losses
from vapmodel.runs import load_run, select_sessions
from vapmodel.train import RunData, linear_schedule, train

SESSIONS = {
    "synth/s0": (25 * 12, "en"), "synth/s1": (25 * 10, "fr"), "synth/s2": (25 * 10, "en"),
    "synth/s3": (25 * 9, "fr"),
}


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_split_shards(tmp_path_factory.mktemp("shards"), SESSIONS, n_folds=2)


def config_for(*extra: str):
    return load_config("tiny", [*OVERRIDES, *extra])


def test_selection_applies_split_fold_and_language(shards: Path) -> None:
    train_ids = {e.id for e in select_sessions(shards, "train", 0)}
    test_ids = {e.id for e in select_sessions(shards, "test", 0)}
    assert train_ids and test_ids and not train_ids & test_ids
    english = select_sessions(shards, "train", 0, languages=["en"])
    assert {e.language for e in english} <= {"en"}
    assert select_sessions(shards, "train", 0, corpora=["noxij"]) == []


def test_a_small_batch_is_overfitted(shards: Path) -> None:
    config = config_for("model.finetune=full", "model.dim=32", "model.context_limit_s=2.0")
    torch.manual_seed(0)
    model = build_model(config, FrameConvBackbone()).train()
    data = RunData.from_config(shards, config)
    stream = WindowStream(session_shards(shards, data.train), data.spec, 2, model.input_features)
    batch = next(iter(stream))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(100):
        loss = compute_losses(model(batch["features"]), batch["va"], model.codec, config.loss)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    # the median of the last ten steps: at lr 1e-2 on one batch Adam's loss still spikes now and
    # then, and whether a spike falls on the very last step depends on float rounding
    assert float(np.median(losses[-10:])) < 0.2 * losses[0], losses[::10]


def test_linear_schedule_warms_up_then_decays_to_zero() -> None:
    factors = [linear_schedule(s, 2, 10) for s in range(11)]
    assert factors[:2] == [0.5, 1.0] and factors[2] == 1.0 and factors[10] == 0.0
    assert all(a >= b for a, b in zip(factors[2:], factors[3:]))


def seeded_backbone() -> FrameConvBackbone:
    torch.manual_seed(0)  # the test backbone is built outside train(), before its seeding
    return FrameConvBackbone()


class StopAfterFirstEpoch(L.Callback):
    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        trainer.should_stop = True


def test_run_files_and_resume_give_the_same_state(shards: Path, tmp_path: Path) -> None:
    config = config_for()
    straight = train(config, shards, tmp_path / "straight", seeded_backbone(), progress=False)
    for name in ("config.yaml", "run.json", "best.safetensors", "last.safetensors", "checkpoints/last.ckpt"):
        assert (straight / name).is_file(), name
    assert (straight / "logs" / "csv" / "version_0" / "metrics.csv").read_text().count("\n") > 2

    interrupted = tmp_path / "interrupted"
    train(config, shards, interrupted, seeded_backbone(), progress=False, callbacks=[StopAfterFirstEpoch()])
    first_epoch = load_file(interrupted / "last.safetensors")
    train(config, shards, interrupted, FrameConvBackbone(), resume=True, progress=False)
    resumed, reference = load_file(interrupted / "last.safetensors"), load_file(straight / "last.safetensors")
    assert resumed.keys() == reference.keys()
    assert any(not torch.equal(first_epoch[k], resumed[k]) for k in resumed)  # it trained on
    for key in reference:
        torch.testing.assert_close(resumed[key], reference[key], rtol=0, atol=1e-6, msg=key)

    model, loaded_config, info = load_run(straight, "last", FrameConvBackbone())
    assert loaded_config == config and info.causal is True
    assert torch.equal(model.state_dict()["vap_head.weight"], reference["vap_head.weight"])
