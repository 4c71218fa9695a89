"""Fault injection on checkpoint loading: planted code never runs, bad files fail naming themselves.

Every backbone reads its pretrained weights through
:func:`vapmodel.backbones.checkpoints.load_checkpoint`, so each file kind the loaders accept
(``.pt``/``.pth``/``.model`` state dicts in zip and legacy format, Lightning ``.ckpt``,
fairseq ``.pt`` with config objects, TorchScript ``.pt``, ``.safetensors``) is planted or
damaged here and read through it.
"""

from __future__ import annotations

import argparse
import os

import pytest
import torch
from helpers import OVERRIDES, write_split_shards
from safetensors.torch import save_file
from torch import nn

from vapdata.cliutil import error_message
from vapdata.shards import ShardFormatError
from vapmodel.backbones import build_backbone
from vapmodel.backbones.checkpoints import (
    CheckpointError,
    SkippedObject,
    load_checkpoint,
    load_state_dict_strict,
    torchscript_allowed,
)
from vapmodel.cli import main


class CreatesFile:
    """Unpickling this calls ``open(target, "w")``: a file appears if the payload runs."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return open, (self.target, "w")


class RunsShell:
    """Unpickling this calls ``os.system``: PyTorch refuses ``os`` globals outright."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return os.system, (f"touch {self.target}",)


class ExecutesCode:
    """Unpickling this calls ``exec`` on Python source that would create a file."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return exec, (f"open({self.target!r}, 'w').close()",)


WEIGHT = torch.arange(6, dtype=torch.float32).reshape(2, 3)


def planted_state(target) -> dict:
    return {"layer.weight": WEIGHT, "payload": CreatesFile(target), "code": ExecutesCode(target)}


@pytest.mark.parametrize(
    ("name", "zipfile", "wrap"),
    [
        ("pretrain_TalkSet.model", True, lambda s: s),
        ("weights.pth", False, lambda s: s),
        ("whisper-flamingo.ckpt", True, lambda s: {"state_dict": s, "hyper_parameters": argparse.Namespace(lr=1)}),
        ("cpc_audio.pt", False, lambda s: {"weights": s, "config": argparse.Namespace(hidden=2)}),
    ],
    ids=["zip-model", "legacy-pth", "lightning-ckpt", "legacy-cpc-pt"],
)
def test_planted_payloads_never_run_and_tensors_load(tmp_path, name, zipfile, wrap):
    target = tmp_path / "created_by_unpickling"
    path = tmp_path / name
    torch.save(wrap(planted_state(target)), path, _use_new_zipfile_serialization=zipfile)
    checkpoint = load_checkpoint(path)
    assert not target.exists()
    state = checkpoint.get("state_dict", checkpoint.get("weights", checkpoint))
    torch.testing.assert_close(state["layer.weight"], WEIGHT)
    assert isinstance(state["payload"], SkippedObject) and isinstance(state["code"], SkippedObject)
    assert "open" in repr(state["payload"]) and "exec" in repr(state["code"])


@pytest.mark.parametrize("zipfile", [True, False], ids=["zip", "legacy"])
def test_os_globals_are_refused_with_the_file_named(tmp_path, zipfile):
    target = tmp_path / "created_by_unpickling"
    path = tmp_path / "planted.pt"
    torch.save({"w": WEIGHT, "payload": RunsShell(target)}, path, _use_new_zipfile_serialization=zipfile)
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path)
    message = str(error.value)
    assert not target.exists()
    assert str(path) in message and "system" in message and "\n" not in message


def test_planted_weights_are_not_loaded_into_a_module(tmp_path):
    path = tmp_path / "planted.pt"
    torch.save({"weight": CreatesFile(tmp_path / "x"), "bias": torch.zeros(2)}, path)
    with pytest.raises(CheckpointError, match=r"mis-shaped key\(s\): weight: checkpoint open, model \(2, 3\)"):
        load_state_dict_strict(nn.Linear(3, 2), load_checkpoint(path), source=str(path))
    assert not (tmp_path / "x").exists()


class Scripted(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x)


@pytest.fixture
def torchscript_file(tmp_path):
    """A TorchScript archive (torch.jit is deprecated upstream, but such files exist)."""
    path = tmp_path / "pretrain_TalkSet.pt"
    torch.jit.save(torch.jit.script(Scripted()), str(path))
    return path


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_torchscript_is_refused_unless_allowed(torchscript_file):
    with pytest.raises(CheckpointError, match="TorchScript.*allow_torchscript") as error:
        load_checkpoint(torchscript_file)
    assert str(torchscript_file) in str(error.value)
    with torchscript_allowed():
        state = load_checkpoint(torchscript_file)
    assert set(state) == {"linear.weight", "linear.bias"}
    with pytest.raises(CheckpointError):  # the permission ends with the block
        load_checkpoint(torchscript_file)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_backbone_option_allow_torchscript_reaches_the_loader(torchscript_file):
    with pytest.raises(CheckpointError, match="TorchScript"):
        build_backbone("talknet", checkpoint=str(torchscript_file))
    with pytest.raises(CheckpointError, match="does not fit"):  # read, then strictly checked
        build_backbone("talknet", checkpoint=str(torchscript_file), allow_torchscript=True)


def corrupt_files(tmp_path) -> dict[str, object]:
    """Damaged files of every kind: truncated zip/legacy pickles, random bytes, bad safetensors."""
    torch.save({"w": WEIGHT}, tmp_path / "good.pt")
    torch.save({"w": WEIGHT}, tmp_path / "good_legacy.pt", _use_new_zipfile_serialization=False)
    save_file({"w": WEIGHT}, str(tmp_path / "good.safetensors"))
    data = {name: (tmp_path / name).read_bytes() for name in ("good.pt", "good_legacy.pt", "good.safetensors")}
    flipped = bytearray(data["good.safetensors"])
    flipped[10:40] = b"\xff" * 30  # inside the JSON header
    files = {
        "truncated.pt": data["good.pt"][: len(data["good.pt"]) // 2],
        "truncated_legacy.pth": data["good_legacy.pt"][:-60],
        "random.ckpt": os.urandom(4096),
        "empty.pt": b"",
        "text.model": b"this is not a checkpoint\n",
        "truncated.safetensors": data["good.safetensors"][:-10],
        "bad_header.safetensors": bytes(flipped),
    }
    for name, content in files.items():
        (tmp_path / name).write_bytes(content)
    return files


def test_corrupt_files_give_one_line_errors_naming_them(tmp_path):
    for name in corrupt_files(tmp_path):
        path = tmp_path / name
        with pytest.raises(CheckpointError) as error:
            load_checkpoint(path)
        message = str(error.value)
        assert message.startswith(str(path)) and "\n" not in message, message


class AttributeDict(dict):
    """Like Lightning's ``hyper_parameters`` container: a dict subclass, pickled with SETITEMS."""


@pytest.mark.parametrize("zipfile", [True, False], ids=["zip", "legacy"])
def test_dict_subclasses_load_from_zip_and_are_refused_clearly_from_legacy(tmp_path, zipfile):
    target = tmp_path / "created_by_unpickling"
    path = tmp_path / "last.ckpt"
    hyper = AttributeDict(lr=0.1, payload=CreatesFile(target))
    torch.save({"state_dict": {"w": WEIGHT}, "hyper_parameters": hyper}, path,
               _use_new_zipfile_serialization=zipfile)
    if zipfile:
        checkpoint = load_checkpoint(path)
        torch.testing.assert_close(checkpoint["state_dict"]["w"], WEIGHT)
        assert isinstance(checkpoint["hyper_parameters"], SkippedObject)
    else:
        with pytest.raises(CheckpointError, match="refused to unpickle"):
            load_checkpoint(path)
    assert not target.exists()


def test_train_with_a_corrupt_backbone_checkpoint_is_a_one_line_error(tmp_path, capsys):
    shards = write_split_shards(tmp_path / "shards", {"s/a": (25 * 9, "en"), "s/b": (25 * 9, "en"),
                                                      "s/c": (25 * 9, "en")}, n_folds=1)
    bad = tmp_path / "pretrain_TalkSet.model"
    bad.write_bytes(b"this is not a checkpoint")
    code = main(["train", "--shards", str(shards), "--config", "tiny", "--out", str(tmp_path / "run"),
                 "--no-progress", *[f"--set={o}" for o in OVERRIDES], f"--set=backbone.options.checkpoint={bad}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and str(bad) in err and len(err.splitlines()) == 1


class _DamagedShards(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 1

    def __getitem__(self, index: int):
        raise ShardFormatError("shards/noxi-001-000000.tar: truncated inside member 3")


def test_an_error_in_a_loader_worker_is_one_line_naming_the_file():
    """A worker's error reaches the main process with the worker's traceback in front;
    the command still prints the original one line."""
    loader = torch.utils.data.DataLoader(_DamagedShards(), num_workers=1)
    with pytest.raises(ShardFormatError) as caught:
        next(iter(loader))
    assert "Original Traceback" in str(caught.value)
    assert error_message(caught.value) == "shards/noxi-001-000000.tar: truncated inside member 3"
