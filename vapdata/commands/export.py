"""`vapdata export lhotse --shards DIR --out M`: built shards as a corpus for other toolkits.

``lhotse``: a RecordingSet and a SupervisionSet (one supervision per VA segment and speaker)
with the 16 kHz audio as FLAC and the face crops as videos under ``M`` (docs/interop.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, check_outputs, existing_dir

FORMATS = ("lhotse",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("format", choices=FORMATS, help="what to write")
    parser.add_argument("--shards", type=existing_dir, required=True, help="built shard directory")
    parser.add_argument("--out", type=Path, required=True, metavar="M", help="output folder (media + manifests)")
    parser.add_argument("--session", dest="sessions", action="append", default=[], metavar="ID",
                        help="export only this session (repeatable; default: every indexed session)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        import lhotse  # noqa: F401  (imports torch: only here, never on vapdata's import path)
    except ImportError:
        raise CommandError("lhotse is not installed: `pip install lhotse` (or the toolkit's `dev` extra)") from None
    from vapdata.lhotse_export import export_lhotse

    check_outputs(dirs={"--out": args.out})
    result = export_lhotse(args.shards, args.out, args.sessions or None, progress=not args.no_progress)
    speech = ", ".join(f"{key} {seconds:.1f} s" for key, seconds in result.speech_s.items())
    reused = f"; media of {len(result.reused)} sessions already there" if result.reused else ""
    print(f"{result.n_recordings} recordings, {result.n_supervisions} supervisions (speech {speech}){reused}: "
          f"{result.recordings}, {result.supervisions}")  # fmt: skip
    return 0
