"""`vapdata build <corpus> --root DIR [--out shards]`: build WebDataset shards of a corpus."""

from __future__ import annotations

import argparse
import platform
import sys

from vapdata.cliutil import (
    CommandError,
    comma_list,
    existing_dir,
    existing_file,
    non_negative_int,
    positive_float,
    positive_int,
)

EXIT_STOPPED = 3  # the build stopped before the end (disk full); 1: sessions failed; 2: usage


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vapdata.corpora import CORPORA
    from vapdata.faces.crop import CROP_PRESETS, DEFAULT_CROP
    from vapdata.faces.detectors import DETECTORS
    from vapdata.va import SOURCES

    parser.add_argument("corpus", choices=CORPORA, help="which corpus the folder holds")
    parser.add_argument("--root", type=existing_dir, required=True, help="corpus folder")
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
    group = parser.add_argument_group("layout")
    group.add_argument("--chunk-s", type=positive_float, default=60.0, help="chunk (sample) length")
    group.add_argument("--window-s", type=positive_float, default=12.0,
                       help="training window (context + future) that must fit in one chunk")
    group.add_argument("--stride-s", type=positive_float, default=0.5, help="window stride")
    group.add_argument("--shard-mb", type=positive_float, default=256.0, help="target shard size")
    group = parser.add_argument_group("faces")
    group.add_argument("--detector", choices=list(DETECTORS), default="haar", help="face detector")
    group.add_argument("--detector-option", type=key_value, action="append", default=[],
                       metavar="KEY=VALUE", help="detector option, e.g. model=/path/yunet.onnx")
    group.add_argument("--crop", choices=list(CROP_PRESETS), default=DEFAULT_CROP,
                       help="face crop framing: TalkNet's (calibrated per detector), the detector "
                       "box, or the whole head (docs/build.md)")
    group.add_argument("--face-lookahead", type=non_negative_int, default=0, metavar="N",
                       help="frames of later video a frame's face crop may use; 0 = causal, "
                       "18 = the former offline pipeline")
    group.add_argument("--face-crf", type=int, default=20, help="H.264 quality of the face crops")
    group.add_argument("--face-preset", default="medium", help="x264 preset of the face crops")
    group = parser.add_argument_group("voice activity and alignment")
    group.add_argument("--va-source", choices=["auto", *SOURCES], default="auto",
                       help="where VA comes from (see docs/build.md)")
    group.add_argument("--va-scheme", default=None, help="NOVA scheme to take VA from")
    group.add_argument("--va-annotator", default=None, help="NOVA annotator to take VA from")
    group.add_argument("--av-shift", action="store_true",
                       help="shift each video by its estimated audio-video offset")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace):
    """The BuildConfig the flags describe (errors name the flag)."""
    from vapdata.build import BuildConfig

    config = BuildConfig(
        chunk_s=args.chunk_s,
        window_s=args.window_s,
        stride_s=args.stride_s,
        shard_bytes=int(args.shard_mb * 1024 * 1024),
        detector=args.detector,
        detector_options=dict(args.detector_option),
        crop=args.crop,
        face_lookahead=args.face_lookahead,
        face_crf=args.face_crf,
        face_preset=args.face_preset,
        va_source=args.va_source,
        va_scheme=args.va_scheme,
        va_annotator=args.va_annotator,
        av_shift=args.av_shift,
    )
    from vapdata.shards import LayoutError

    try:
        config.layout  # noqa: B018 - validates chunk/window/stride
    except LayoutError as error:
        raise CommandError(f"--chunk-s/--window-s/--stride-s: {error}") from None
    return config


def run(args: argparse.Namespace) -> int:
    from vapdata.build import build_corpus
    from vapdata.build.lock import BuildLockedError
    from vapdata.corpora import discover
    from vapdata.corpora.manifest import ManifestError

    config = config_from_args(args)
    try:
        sessions = discover(args.corpus, args.root, args.manifest)
    except ManifestError as error:
        raise CommandError(str(error)) from None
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
    try:
        outcome = build_corpus(
            sessions, args.out, config, jobs=args.jobs, part=args.part, force=args.force,
            progress=not args.no_progress, provenance=provenance, wait=args.wait,
        )
    except BuildLockedError as error:
        raise CommandError(str(error)) from None
    print(summary_text(outcome))
    if outcome.stop_reason:
        print(f"vapdata build: error: build stopped: {outcome.stop_reason}; free space and run "
              "the same command again to finish", file=sys.stderr)
        return EXIT_STOPPED
    return 0 if outcome.ok else 1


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
