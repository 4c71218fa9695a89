"""Frozen-frontend feature cache: same windows, same losses, same metrics; mismatches refused."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from helpers import OVERRIDES, write_test_shards

from vapdata.index import read_index, write_index
from vapdata.splits import SplitSession, make_splits, write_splits
from vapmodel.cache import CacheError, build_cache, check_cache, prepared_model, stream_inputs
from vapmodel.cli import main
from vapmodel.config import load_config
from vapmodel.data import WindowSpec, WindowStream, make_loader
from vapmodel.evaluate import evaluate_run
from vapmodel.train import train

SESSIONS = {"synth/s0": (25 * 10, "en"), "synth/s1": (25 * 9, "fr"), "synth/s2": (25 * 9, "en"),
            "synth/s3": (25 * 8, "fr")}  # fmt: skip
LORA = [*OVERRIDES, "model.finetune=lora", "train.val_events=false"]  # tiny TalkNet, LoRA on its attention


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("shards")
    entries = write_test_shards(root, SESSIONS)
    sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(root / "splits.json", make_splits(sessions, n_folds=2, seed=0))
    return root


@pytest.fixture(scope="module")
def cache32(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cache32")
    build_cache(load_config("tiny", LORA), shards, out, "float32", progress=False)
    return out


def model_batches(shards: Path, overrides: list[str], lead: bool = True) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(VAP logits, VA logits) of every evaluation window, as a run with these overrides reads them."""
    config = load_config("tiny", overrides)
    model = prepared_model(config)
    entries = read_index(shards)
    inputs = stream_inputs(model, config, shards, entries, WindowSpec.from_config(config.data))
    if not lead:
        inputs["spec"] = replace(inputs["spec"], lead_frames=0)
    with torch.no_grad():
        outputs = [model(batch["features"]) for batch in WindowStream(**inputs, batch_size=3)]
    return [(out.vap_logits, out.va_logits) for out in outputs]


@pytest.mark.parametrize("modality", ["av", "audio"])
def test_cached_windows_give_the_outputs_of_raw_windows(shards: Path, tmp_path: Path, modality: str) -> None:
    overrides = [*LORA, f"model.modality={modality}"]
    cache = tmp_path / "cache"
    build_cache(load_config("tiny", overrides), shards, cache, "float32", progress=False)
    raw = model_batches(shards, overrides)
    cached = model_batches(shards, [*overrides, f"data.feature_cache={cache}"])
    assert len(raw) == len(cached) > 3
    for (vap_raw, va_raw), (vap_cached, va_cached) in zip(raw, cached):
        torch.testing.assert_close(vap_cached, vap_raw, rtol=0, atol=1e-5)
        torch.testing.assert_close(va_cached, va_raw, rtol=0, atol=1e-5)
    if modality == "av":  # without the lead-in a window's first frames see zeros instead of their past
        unled = model_batches(shards, overrides, lead=False)
        assert max(float((a - b).abs().max()) for (a, _), (b, _) in zip(unled, raw)) > 1e-4


class LossRecorder(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def train_losses(shards: Path, run_dir: Path, *extra: str) -> list[float]:
    recorder = LossRecorder()
    config = load_config("tiny", [*LORA, "train.epochs=2", "train.max_steps_per_epoch=3", *extra])
    train(config, shards, run_dir, progress=False, callbacks=[recorder], accelerator="cpu")
    return recorder.losses


def test_training_on_the_cache_gives_the_losses_of_raw_inputs(shards: Path, cache32: Path, tmp_path: Path) -> None:
    raw = train_losses(shards, tmp_path / "raw")  # speaker swap at p = 0.5 in both
    cached = train_losses(shards, tmp_path / "cached", f"data.feature_cache={cache32}")
    assert len(raw) == len(cached) == 6
    assert max(abs(a - b) for a, b in zip(raw, cached)) < 1e-5, (raw, cached)

    half = tmp_path / "cache16"
    build_cache(load_config("tiny", LORA), shards, half, "float16", progress=False)
    rounded = train_losses(shards, tmp_path / "cached16", f"data.feature_cache={half}")
    assert max(abs(a - b) / abs(a) for a, b in zip(raw, rounded)) < 1e-4, (raw, rounded)  # docs/training.md

    # evaluation through the cache: the same report
    run = tmp_path / "cached"
    with_cache = evaluate_run(run, shards, "test", progress=False)
    config = yaml.safe_load((run / "config.yaml").read_text())
    config["data"]["feature_cache"] = None
    (run / "config.yaml").write_text(yaml.safe_dump(config))
    without = evaluate_run(run, shards, "test", progress=False)
    assert json.dumps({k: v for k, v in with_cache.items() if k != "meta"}) == json.dumps(
        {k: v for k, v in without.items() if k != "meta"}
    )


def test_bf16_mixed_precision_trains_on_cpu(shards: Path, cache32: Path, tmp_path: Path) -> None:
    losses = train_losses(shards, tmp_path / "bf16", "train.precision=bf16-mixed", f"data.feature_cache={cache32}")
    assert len(losses) == 6 and all(torch.isfinite(torch.tensor(losses)))


def test_a_cache_that_does_not_fit_is_refused(shards: Path, cache32: Path, tmp_path: Path) -> None:
    entries = read_index(shards)

    def check(*extra: str, shards_dir: Path = shards) -> None:
        config = load_config("tiny", [*LORA, *extra])
        check_cache(cache32, prepared_model(config), config, read_index(shards_dir))

    check()  # the cache fits its own config
    with pytest.raises(CacheError, match="modality"):
        check("model.modality=audio")
    with pytest.raises(CacheError, match="frontend_weights_sha256"):
        check("train.seed=1")  # other random frontend weights
    with pytest.raises(CacheError, match="model.finetune=full trains"):
        check("model.finetune=full")
    changed = tmp_path / "changed"
    shutil.copytree(shards, changed)
    entries[0].shards[0].sha256 = "0" * 64
    write_index(changed, entries)
    with pytest.raises(CacheError, match=f"shards of session {entries[0].id} changed"):
        check(shards_dir=changed)
    with pytest.raises(CacheError, match="not a feature cache"):
        check_cache(tmp_path, prepared_model(load_config("tiny", LORA)), load_config("tiny", LORA), entries)


def test_the_cache_command_resumes_and_reports_errors_in_one_line(
    shards: Path, cache32: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "cache"
    args = ["cache", "--shards", str(shards), "--config", "tiny", "--out", str(out), "--dtype", "float32",
            "--no-progress", *[a for o in LORA for a in ("--set", o)]]  # fmt: skip
    assert main(args) == 0
    shard = sorted(out.glob("*.tar"))[0]
    first_bytes = shard.read_bytes()
    shard.unlink()  # as if the first run had stopped before this session
    assert main(args) == 0
    assert "1 sessions computed, 3 already cached" in capsys.readouterr().out
    assert shard.read_bytes() == first_bytes == (cache32 / shard.name).read_bytes()

    assert main([*args[:-2], "--set", "model.modality=video"]) == 2
    error = capsys.readouterr().err
    assert "holds a cache for another setup (modality differ)" in error and error.count("\n") == 1
    assert main([*args, "--set", "model.finetune=full"]) == 2
    assert "trains TalkNet's frontend" in capsys.readouterr().err
    run = tmp_path / "run"
    train_args = ["train", "--shards", str(shards), "--config", "tiny", "--out", str(run), "--no-progress",
                  *[a for o in LORA for a in ("--set", o)], "--set", "model.modality=video",
                  "--set", f"data.feature_cache={cache32}"]  # fmt: skip
    assert main(train_args) == 2
    error = capsys.readouterr().err
    assert "was built for another frontend (modality differ)" in error and error.count("\n") == 1
    assert not run.exists()  # refused before the run directory is written


def test_persistent_loader_workers_shuffle_each_epoch_as_the_main_process_does(shards: Path) -> None:
    config = load_config("tiny", LORA)
    model = prepared_model(config)
    entries = read_index(shards)
    inputs = stream_inputs(model, config, shards, entries, WindowSpec.from_config(config.data))

    def epochs(workers: int) -> list[list[tuple[str, float]]]:
        stream = WindowStream(**inputs, batch_size=2, batches_per_rank=3, seed=0, shuffle_size=8)
        loader = make_loader(stream, workers)
        return [[(s, float(t)) for b in loader for s, t in zip(b["session"], b["start_s"])] for _ in range(2)]

    in_process, in_worker = epochs(0), epochs(1)
    assert in_process == in_worker and in_process[0] != in_process[1]


def test_cache_json_is_read_as_a_typed_record(tmp_path):
    from vapmodel.cache import CACHE_FORMAT, read_cache_info

    shard = {"name": "s-000000.tar", "sha256": "ab" * 32, "bytes": 10, "samples": 1}
    record = {"key": {"format": CACHE_FORMAT}, "dtype": "float16",
              "sessions": {"a/1": {"source_shards": {"x.tar": "cd" * 32}, "cache_shards": [shard], "frames": 9}}}
    path = tmp_path / "cache.json"
    path.write_text(json.dumps(record))
    info = read_cache_info(tmp_path)
    assert info.sessions["a/1"].cache_shards[0].samples == 1 and info.to_dict() == record
    del record["sessions"]["a/1"]["frames"]
    path.write_text(json.dumps(record))
    with pytest.raises(CacheError, match=f"{path}: sessions.a/1: missing frames"):
        read_cache_info(tmp_path)
    path.write_text(json.dumps({**record, "key": {"format": 1}}))  # format 1 listed shard names only
    with pytest.raises(CacheError, match="a cache of format 1, this toolkit reads format 2"):
        read_cache_info(tmp_path)
