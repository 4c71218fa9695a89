"""Two-process CPU DDP (gloo) through torchrun: equal batches per rank, weights kept in sync."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import write_test_shards

from vapdata.splits import SplitSession, make_splits, write_splits

TESTS = Path(__file__).resolve().parent

WORKER = """
import json, sys
from pathlib import Path
import lightning as L
import torch
from helpers import OVERRIDES, FrameConvBackbone
from vapmodel.config import load_config
from vapmodel.train import train

class Record(L.Callback):
    def on_train_end(self, trainer, module):
        rank = trainer.global_rank
        torch.save(module.model.state_dict(), out / f"rank{rank}.pt")
        info = {"world": trainer.world_size, "steps": trainer.global_step, "strategy": type(trainer.strategy).__name__}
        (out / f"rank{rank}.json").write_text(json.dumps(info))

shards, out = Path(sys.argv[1]), Path(sys.argv[2])
torch.manual_seed(0)
config = load_config("tiny", OVERRIDES + ["train.epochs=1", "train.max_steps_per_epoch=0", "train.val_events=false"])
train(config, shards, out / "run", FrameConvBackbone(), progress=False, callbacks=[Record()], accelerator="cpu")
"""


@pytest.mark.slow
def test_two_process_gloo_ddp_trains_in_step(tmp_path: Path) -> None:
    shards = tmp_path / "shards"
    # unequal sessions: the ranks' shards hold different numbers of windows
    entries = write_test_shards(
        shards, {"synth/a": (25 * 14, "en"), "synth/b": (25 * 9, "en"), "synth/c": (25 * 9, "fr"),
                 "synth/d": (25 * 12, "fr"), "synth/e": (25 * 9, "en")},
    )
    sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(shards / "splits.json", make_splits(sessions, n_folds=1, seed=0))
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
               str(script), str(shards), str(tmp_path)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    infos = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(i["world"] == 2 and i["strategy"] == "DDPStrategy" for i in infos)
    assert infos[0]["steps"] == infos[1]["steps"] > 0
    states = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    for key in states[0]:
        torch.testing.assert_close(states[0][key], states[1][key], msg=key)
    assert (tmp_path / "run" / "last.safetensors").is_file()
