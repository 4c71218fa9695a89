"""`vapdata build <corpus> --root DIR [--out shards] [--config FILE] [--set key=value ...]`:
build WebDataset shards of a corpus.

The build's settings (:class:`~vapdata.build.BuildConfig`) are read as `vapmodel train`
reads its own (:mod:`vapdata.settings`): a YAML file, then ``--set``, then the shorthand
flags of :data:`SHORTHANDS` (``--crop``, ``--face-lookahead``, ...), each derived from its
setting's type, range and default; ``--print-config`` prints them and stops.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vapdata.cliutil import (
    CommandError,
    add_settings_arguments,
    check_outputs,
    comma_list,
    existing_dir,
    existing_file,
    positive_int,
    printed_config,
)
from vapdata.errors import DiskFullError
from vapdata.settings import Sources, build_settings, read_yaml, setting_range


def part_spec(text: str) -> tuple[int, int]:
    """argparse type: ``i/n`` with 1 <= i <= n."""
    try:
        part, total = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n such as 2/8, got {text!r}") from None
    if not 1 <= part <= total:
        raise argparse.ArgumentTypeError(f"need 1 <= i <= n in i/n, got {text!r}")
    return part, total


def key_value(text: str) -> tuple[str, str]:
    """argparse type: ``key=value``."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key, value


@dataclass(frozen=True)
class Shorthand:
    """A build flag that sets one :class:`~vapdata.build.BuildConfig` setting, as
    ``--set KEY=VALUE`` would (flags win over ``--set``, which wins over ``--config``)."""

    flag: str
    key: str
    group: str
    help: str
    metavar: str | None = None
    scale: int = 1  # setting = flag value x scale (MiB -> bytes)


SHORTHANDS = (
    Shorthand("--chunk-s", "chunk_s", "layout", "chunk (sample) length in seconds"),
    Shorthand("--window-s", "window_s", "layout", "training window (context + future) that must fit in one chunk"),
    Shorthand("--stride-s", "stride_s", "layout", "window stride"),
    Shorthand("--shard-mb", "shard_bytes", "layout", "target shard size in MiB", scale=1024 * 1024),
    Shorthand("--detector", "detector", "faces", "face detector"),
    Shorthand("--detector-option", "detector_options", "faces", "detector option, e.g. model=/path/yunet.onnx "
              "(repeatable; the value stays a string)", metavar="KEY=VALUE"),
    Shorthand("--crop", "crop", "faces", "face crop framing: TalkNet's (calibrated per detector), the detector "
              "box, or the whole head (docs/build.md)"),
    Shorthand("--face-lookahead", "face_lookahead", "faces", "frames of later video a frame's face crop may use; "
              "0 = causal, 18 = the former offline pipeline", metavar="N"),
    Shorthand("--face-crf", "face_crf", "faces", "H.264 quality of the face crops"),
    Shorthand("--face-preset", "face_preset", "faces", "x264 preset of the face crops"),
    Shorthand("--va-source", "va_source", "voice activity and alignment", "where VA comes from (see docs/build.md)"),
    Shorthand("--va-scheme", "va_scheme", "voice activity and alignment", "NOVA scheme to take VA from"),
    Shorthand("--va-annotator", "va_annotator", "voice activity and alignment", "NOVA annotator to take VA from"),
    Shorthand("--av-shift", "av_shift", "voice activity and alignment",
              "shift each video by its estimated audio-video offset"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vapdata.corpora import CORPORA

    parser.add_argument("corpus", nargs="?", choices=CORPORA,
                        help="which corpus the folder holds (needed unless --print-config)")
    parser.add_argument("--root", type=existing_dir, default=None, help="corpus folder (needed unless --print-config)")
    parser.add_argument("--manifest", type=existing_file, default=None,
                        help="session manifest (CSV/JSON/YAML); needed for edr and dyadic")
    parser.add_argument("--out", default="shards", help="shard directory (created)")
    parser.add_argument("-j", "--jobs", type=positive_int, default=1,
                        help="sessions built in parallel (one process each)")
    parser.add_argument("--part", type=part_spec, default=(1, 1), metavar="I/N",
                        help="build only every N-th session starting at the I-th (cluster array "
                        "jobs); merge the partial indexes with `vapdata index`")
    parser.add_argument("--force", action="store_true", help="rebuild sessions that are up to date")
    parser.add_argument("--wait", action="store_true",
                        help="wait for another build of --out to end instead of failing")
    parser.add_argument("--sessions", type=comma_list, default=None, metavar="ID,...",
                        help="build only these session ids (e.g. noxi/001,noxi/002)")
    group = parser.add_argument_group("settings (what changes the shards' bytes; docs/build.md)")
    add_settings_arguments(group, example="face_crf=18", config_help=(
        "YAML file of build settings (keys as --print-config writes them); flags and --set override it"))
    groups: dict[str, argparse._ArgumentGroup] = {}
    for shorthand in SHORTHANDS:
        group = groups.get(shorthand.group) or groups.setdefault(
            shorthand.group, parser.add_argument_group(f"{shorthand.group} (shorthands of settings)"))
        group.add_argument(shorthand.flag, **shorthand_options(shorthand))
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def shorthand_options(shorthand: Shorthand) -> dict[str, Any]:
    """argparse options of a shorthand flag, from its setting's type, range and default."""
    from vapdata.build import BuildConfig
    from vapdata.faces.detectors import DETECTORS

    f = next(f for f in dataclasses.fields(BuildConfig) if f.name == shorthand.key)
    hint = typing.get_type_hints(BuildConfig)[f.name]
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    shown = default / shorthand.scale if shorthand.scale != 1 else default
    options: dict[str, Any] = {
        "default": argparse.SUPPRESS, "dest": shorthand.key,
        "metavar": shorthand.metavar or shorthand.flag.lstrip("-").replace("-", "_").upper(),
        "help": f"{shorthand.help} (setting {f.name}; default {shown})",
    }
    limits = setting_range(f)
    if hint is bool:
        return {**options, "action": "store_const", "const": True, "metavar": None}
    if hint == dict[str, Any]:
        return {**options, "type": key_value, "action": "append"}
    if shorthand.key == "detector":
        return {**options, "choices": list(DETECTORS), "metavar": None}
    if limits is not None and limits.choices:
        return {**options, "choices": list(limits.choices), "metavar": None}
    number = next((t for t in (int, float) if hint is t), None)
    if number is None:
        return {**options, "type": str}
    scale = shorthand.scale

    def parse(text: str) -> int | float:
        try:
            value = float(text) if scale != 1 else number(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'a whole number' if number is int else 'a number'}, "
                                             f"got {text!r}") from None  # fmt: skip
        problem = limits and limits.problem(number(value * scale))
        if problem:
            raise argparse.ArgumentTypeError(f"setting {f.name} {problem}")
        return value

    return {**options, "type": parse}


def config_from_args(args: argparse.Namespace):
    """The BuildConfig of --config, then --set, then the shorthand flags (errors name the
    file, --set or flag that gave the bad value)."""
    from vapdata.build import BuildConfig

    sources = Sources(args.config)
    data = read_yaml(args.config) if args.config else {}
    for override in args.overrides:
        sources.override(data, override)
    given = vars(args)
    for shorthand in SHORTHANDS:
        if shorthand.key not in given:
            continue
        value = given[shorthand.key]
        if isinstance(value, list):  # --detector-option KEY=VALUE ...
            for key, item in value:
                sources.flag(data, f"{shorthand.key}.{key}", item, f"{shorthand.flag} {key}={item}")
        else:
            scaled = int(value * shorthand.scale) if shorthand.scale != 1 else value
            sources.flag(data, shorthand.key, scaled, f"{shorthand.flag} {value}")
    config = sources.build(lambda: build_settings(BuildConfig, data))
    sources.build(config.check_detector)
    return config


def run(args: argparse.Namespace) -> int:
    from vapdata.build import build_corpus
    from vapdata.corpora import CORPORA, discover

    config = config_from_args(args)
    if printed_config(args, config):
        return 0
    if args.corpus is None or args.root is None:
        raise CommandError(f"name the corpus and its folder: vapdata build {args.corpus or 'noxi'} --root DIR "
                           f"(corpora: {', '.join(CORPORA)})")  # fmt: skip
    check_outputs(dirs={"--out": Path(args.out)})
    sessions = discover(args.corpus, args.root, args.manifest)
    if args.sessions:
        unknown = sorted(set(args.sessions) - {s.id for s in sessions})
        if unknown:
            raise CommandError(f"--sessions: not found under {args.root}: {', '.join(unknown)}")
        sessions = [s for s in sessions if s.id in set(args.sessions)]
    if not sessions:
        raise CommandError(f"no {args.corpus} sessions found under {args.root}: check --root")
    provenance = {
        "command": " ".join(["vapdata", *sys.argv[1:]]) if sys.argv else "vapdata build",
        "corpus": args.corpus,
        "root": str(args.root.resolve()),
        "manifest": str(args.manifest.resolve()) if args.manifest else None,
        "python": platform.python_version(),
    }
    outcome = build_corpus(
        sessions, args.out, config, jobs=args.jobs, part=args.part, force=args.force,
        progress=not args.no_progress, provenance=provenance, wait=args.wait,
    )
    print(summary_text(outcome))
    if outcome.stop_reason:
        raise DiskFullError(f"build stopped: {outcome.stop_reason}; free space and run the same "
                            "command again to finish")  # fmt: skip
    return 0 if outcome.ok else 1  # 1: some sessions failed (listed above)


def summary_text(outcome) -> str:
    """Counts per status, the failures with their reasons, and where things were written."""
    lines = [
        f"built {outcome.count('ok')}, up to date {outcome.count('skipped')}, "
        f"unusable {outcome.count('unusable')}, failed {outcome.count('failed')}"
        + (f", not built {outcome.count('not built')}" if outcome.count("not built") else "")
    ]
    for record in outcome.records:
        if record["status"] in ("failed", "unusable"):
            lines.append(f"  {record['status']}: {record['id']}: {record['reason']}")
        for warning in record.get("warnings", []):
            lines.append(f"  warning: {record['id']}: {warning}")
    lines.append(f"index: {outcome.index_path}")
    lines.append(f"report: {outcome.report_path}")
    return "\n".join(lines)
