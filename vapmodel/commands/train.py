"""`vapmodel train --shards DIR [--fold K] [--backbone B] [--config FILE] [--set k=v ...] --out RUN`.

Defaults: fold 0 of DIR/splits.json and the paper's TalkNet config (LoRA r = alpha = 16);
`--config tiny` gives a seconds-per-epoch CPU model for trying the toolkit out; `--config demo`
the tiny model trained long enough on the synthetic corpus to show on the live page.
`--backbone NAME` starts from that backbone's packaged config (its options, LoRA r/alpha,
batch size); `--config` and `--set` still override it.
`--resume RUN` continues a run from its last checkpoint with its own config.
Multi-GPU: `torchrun --nproc_per_node N -m vapmodel.cli train ...`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import (
    CommandError,
    add_settings_arguments,
    comma_list,
    existing_dir,
    non_negative_int,
    printed_config,
)
from vapdata.constants import INDEX_NAME, SPLITS_NAME
from vapmodel.backbone_names import BACKBONES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=existing_dir, help="shard directory of `vapdata build` (with splits.json)")
    parser.add_argument("--out", type=Path, default=Path("runs/mmvap"), help="run directory to create")
    parser.add_argument("--fold", type=non_negative_int, default=None, help="fold of splits.json; None: the config's data.fold (0)")
    add_config_arguments(parser)
    parser.add_argument("--corpus", type=comma_list, default=None, help="train on these corpora only, e.g. noxi,noxij")
    parser.add_argument("--languages", type=comma_list, default=None, help="train on these languages only, e.g. en,de,fr")
    parser.add_argument("--resume", type=existing_dir, default=None, metavar="RUN", help="continue this run directory exactly from its last resume point (one stopped before its first starts again)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--backbone, --config, --set and --print-config, shared by train and cv."""
    parser.add_argument("--backbone", choices=BACKBONES, default=None,
                        help="start from this backbone's packaged config (options, LoRA r/alpha, batch size)")
    add_settings_arguments(parser, example="train.lr=3e-4", config_help=(
        "packaged config name (tiny, demo, talknet, whisper_flamingo_small, cpc_resnet, paper_*) "
        "or YAML file, applied over --backbone's; None: talknet, or --backbone's"))


def load_run_config(args: argparse.Namespace, source: str | Path | None, extra: list[str] = ()):
    """The config of --config/--backbone/--set (plus ``extra`` overrides); a ConfigError names the key."""
    from vapmodel.config import load_config

    return load_config(source, [*args.overrides, *extra], backbone=args.backbone)


def selection_overrides(args: argparse.Namespace) -> list[str]:
    """The command-line flags as config overrides (applied after --set, so they win)."""
    extra = []
    if args.fold is not None:
        extra.append(f"data.fold={args.fold}")
    if args.corpus is not None:
        extra.append(f"data.corpora=[{','.join(args.corpus)}]")
    if args.languages is not None:
        extra.append(f"data.languages=[{','.join(args.languages)}]")
    return extra


def check_shards(shards: Path, need_splits: bool = True) -> None:
    """A one-line error unless ``shards`` holds an index (and, when needed, splits.json)."""
    if not (shards / INDEX_NAME).is_file():
        raise CommandError(f"{shards} has no {INDEX_NAME}: build shards first with `vapdata build`")
    if need_splits and not (shards / SPLITS_NAME).is_file():
        raise CommandError(f"{shards} has no {SPLITS_NAME}: run `vapdata splits --shards {shards}` first")


def run(args: argparse.Namespace) -> int:
    from vapmodel.runs import CONFIG_FILE

    if args.resume is not None:
        config_source, run_dir = args.resume / CONFIG_FILE, args.resume
        if not config_source.is_file():
            raise CommandError(f"{args.resume} is not a run directory (no {CONFIG_FILE})")
        if args.backbone or args.config:
            raise CommandError("--resume continues a run with its own config.yaml: drop --backbone/--config")
    else:
        config_source, run_dir = args.config, args.out
    config = load_run_config(args, config_source, selection_overrides(args))
    if printed_config(args, config):
        return 0
    shards = args.shards or (_recorded_shards(run_dir) if args.resume else None)
    if shards is None:
        raise CommandError("--shards DIR is required (the output folder of `vapdata build`)")
    check_shards(shards)
    if args.resume is None and (run_dir / CONFIG_FILE).exists():
        raise CommandError(f"{run_dir} already holds a run: continue it with --resume {run_dir} (a run "
                           "stopped before its first checkpoint starts again from the beginning) or choose another --out")
    from vapmodel.train import train

    train(config, shards, run_dir, resume=args.resume is not None, progress=not args.no_progress)
    print(f"run: {run_dir} (best.safetensors, last.safetensors, config.yaml, logs/)")
    return 0


def _recorded_shards(run_dir: Path) -> Path | None:
    """The shard directory a run was trained on (from its run.json), if recorded."""
    from vapmodel.runs import INFO_FILE, read_run_info

    return Path(read_run_info(run_dir).shards) if (run_dir / INFO_FILE).is_file() else None
