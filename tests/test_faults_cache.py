"""Fault injection on the feature cache: a damaged cache is named, before a run folder exists.

cache.json unreadable, a cache shard truncated, bytes flipped inside one: each is one line
naming the file (docs/reliability.md, "Damaged feature cache"), and `vapmodel cache`
(`--verify` for damage that keeps the size) computes the damaged sessions again.
"""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

import pytest
from helpers import OVERRIDES, one_line_error, write_split_shards

from vapdata.index import read_index
from vapdata.shards import ShardFormatError
from vapmodel.cache import build_cache, prepared_model, stream_inputs
from vapmodel.cli import main
from vapmodel.config import load_config
from vapmodel.data import WindowSpec, WindowStream

SESSIONS = {"synth/s0": (25 * 8, "en"), "synth/s1": (25 * 7, "fr"), "synth/s2": (25 * 7, "en")}
LORA = [*OVERRIDES, "model.finetune=lora", "train.val_events=false"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_split_shards(tmp_path_factory.mktemp("shards"), SESSIONS, n_folds=1)


@pytest.fixture(scope="module")
def pristine(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "cache"
    build_cache(load_config("tiny", LORA), shards, out, "float32", progress=False)
    return out


@pytest.fixture
def cache(pristine: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "cache"))


def sets(*overrides: str) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def train_args(shards: Path, cache: Path, run: Path) -> list[str]:
    return ["train", "--shards", str(shards), "--config", "tiny", "--out", str(run), "--no-progress",
            *sets(*LORA, f"data.feature_cache={cache}")]  # fmt: skip


def cache_args(shards: Path, cache: Path, *extra: str) -> list[str]:
    return ["cache", "--shards", str(shards), "--config", "tiny", "--out", str(cache), "--dtype", "float32",
            "--no-progress", *sets(*LORA), *extra]  # fmt: skip


def flip_member_bytes(shard: Path, suffix: str) -> None:
    """Flip the first bytes of the first member ending in ``suffix`` (the size stays the same)."""
    with tarfile.open(shard) as tar:
        offset = next(m.offset_data for m in tar if m.name.endswith(suffix))
    data = bytearray(shard.read_bytes())
    data[offset : offset + 8] = bytes(b ^ 0xFF for b in data[offset : offset + 8])
    shard.write_bytes(bytes(data))


def test_an_unreadable_cache_json_is_named_before_anything_is_created(
    shards: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    info = cache / "cache.json"
    info.write_text(info.read_text()[:50])
    run = tmp_path / "run"
    assert main(train_args(shards, cache, run)) == 2
    assert f"{info} is unreadable (JSONDecodeError" in one_line_error(capsys)
    assert not run.exists()
    assert main(cache_args(shards, cache)) == 2  # building into it: named too, --overwrite starts again
    assert f"{info} is unreadable" in one_line_error(capsys)
    assert main(cache_args(shards, cache, "--overwrite")) == 0


def test_a_truncated_cache_shard_is_named_before_anything_is_created_and_computed_again(
    shards: Path, pristine: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    shard = sorted(cache.glob("*.tar"))[1]
    shard.write_bytes(shard.read_bytes()[:3000])
    run = tmp_path / "run"
    assert main(train_args(shards, cache, run)) == 2
    error = one_line_error(capsys)
    assert f"{shard}: 3000 bytes, {cache / 'cache.json'} says" in error and "vapmodel cache --verify" in error
    assert not run.exists()
    assert main(cache_args(shards, cache)) == 0
    assert "1 sessions computed, 2 already cached" in capsys.readouterr().out
    assert shard.read_bytes() == (pristine / shard.name).read_bytes()


@pytest.mark.parametrize("member", ["audio.flac", "frontend_visual.npy"])
def test_flipped_bytes_are_named_by_shard_sample_and_member_and_verify_computes_them_again(
    shards: Path, pristine: Path, cache: Path, capsys: pytest.CaptureFixture, member: str
) -> None:
    shard = sorted(cache.glob("*.tar"))[0]
    flip_member_bytes(shard, member)
    config = load_config("tiny", [*LORA, f"data.feature_cache={cache}"])
    entries = read_index(shards)
    inputs = stream_inputs(prepared_model(config), config, shards, entries, WindowSpec.from_config(config.data))
    with pytest.raises(ShardFormatError, match=rf"{shard}: .*__c00000\.{member}: cannot be decoded .*--verify"):
        list(WindowStream(**inputs, batch_size=2))

    assert main(cache_args(shards, cache)) == 0  # the size is right: only a checksum finds it
    assert "0 sessions computed" in capsys.readouterr().out
    assert main(cache_args(shards, cache, "--verify")) == 0
    out = capsys.readouterr().out
    assert f"damaged: {shard}: sha256 differs from {cache / 'cache.json'}" in out and "1 sessions computed" in out
    assert shard.read_bytes() == (pristine / shard.name).read_bytes()
