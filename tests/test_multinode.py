"""Multi-node training as 2 nodes × 1 process on the loopback address (torchrun, gloo), on cached features."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import OVERRIDES, write_test_shards

from vapdata.splits import SplitSession, make_splits, write_splits
from vapmodel.cache import build_cache
from vapmodel.config import load_config
from vapmodel.train import launcher_world

TESTS = Path(__file__).resolve().parent
SETTINGS = [*OVERRIDES, "model.finetune=lora", "train.epochs=1", "train.max_steps_per_epoch=0", "train.val_events=false"]

WORKER = """
import json, sys
from pathlib import Path
import lightning as L
from vapmodel.config import load_config
from vapmodel.train import launcher_world
from vapmodel.train import train

class Record(L.Callback):
    def __init__(self):
        self.sessions, self.batches = set(), 0
    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.sessions.update(batch["session"])
        self.batches += 1
    def on_train_end(self, trainer, module):
        info = {"world": trainer.world_size, "node": trainer.node_rank, "nodes": trainer.num_nodes,
                "batches": self.batches, "steps": trainer.global_step, "sessions": sorted(self.sessions)}
        (out / f"rank{trainer.global_rank}.json").write_text(json.dumps(info))

shards, out, cache = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
config = load_config("tiny", json.loads(sys.argv[4]) + [f"data.feature_cache={cache}"])
train(config, shards, out / "run", progress=False, callbacks=[Record()], accelerator="cpu")
"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_two_nodes_read_disjoint_shards_and_take_the_same_steps(tmp_path: Path) -> None:
    shards = tmp_path / "shards"
    entries = write_test_shards(  # unequal sessions: the ranks' shards hold different numbers of windows
        shards, {"synth/a": (25 * 9, "en"), "synth/b": (25 * 6, "en"), "synth/c": (25 * 6, "fr"),
                 "synth/d": (25 * 8, "fr"), "synth/e": (25 * 6, "en")},
    )  # fmt: skip
    sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(shards / "splits.json", make_splits(sessions, n_folds=1, seed=0))
    build_cache(load_config("tiny", SETTINGS), shards, tmp_path / "cache", progress=False)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}  # fmt: skip
    port = free_port()
    nodes = [
        subprocess.Popen(
            [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc_per_node", "1",
             "--node_rank", str(rank), "--master_addr", "127.0.0.1", "--master_port", str(port),
             str(script), str(shards), str(tmp_path), str(tmp_path / "cache"), json.dumps(SETTINGS)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        for rank in (0, 1)
    ]
    logs = [node.communicate(timeout=300)[0] for node in nodes]
    assert all(node.returncode == 0 for node in nodes), "\n".join(log[-3000:] for log in logs)
    infos = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [(i["world"], i["nodes"], i["node"]) for i in infos] == [(2, 2, 0), (2, 2, 1)]
    assert infos[0]["batches"] == infos[1]["batches"] == infos[0]["steps"] > 0
    assert infos[0]["sessions"] and infos[1]["sessions"]
    assert not set(infos[0]["sessions"]) & set(infos[1]["sessions"])


@pytest.mark.parametrize(
    ("env", "world"),
    [({"LOCAL_WORLD_SIZE": "4", "WORLD_SIZE": "8"}, (4, 2)),
     ({"SLURM_NTASKS": "16", "SLURM_NTASKS_PER_NODE": "8(x2)", "SLURM_NNODES": "2"}, (8, 2)),
     ({"SLURM_NTASKS": "1", "SLURM_NTASKS_PER_NODE": "1"}, None), ({}, None)],
)  # fmt: skip
def test_the_launcher_sets_devices_and_nodes(monkeypatch: pytest.MonkeyPatch, env: dict, world) -> None:
    for name in ("LOCAL_WORLD_SIZE", "WORLD_SIZE", "SLURM_NTASKS", "SLURM_NTASKS_PER_NODE", "SLURM_NNODES"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert launcher_world() == world
