"""`vapmodel predict --checkpoint RUN (--audio ... | --manifest M | --shards DIR --session ID) --out F`.

Per-frame p_now, p_future, VA and face presence of one session through the streaming
path (each frame once), as a Parquet or CSV table; ``--events`` the predicted turn-taking
moments at the run's tuned thresholds (JSON), ``--png`` a timeline picture, ``--annotations``
NOVA, ELAN and Praat files of both (vapmodel.prediction_annotations).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, check_outputs, existing_dir, existing_file, positive_int
from vapmodel.commands.export import add_engine_arguments

MOMENT_COLOURS = {"shift": "tab:green", "hold": "tab:red", "pred_shift": "tab:olive", "pred_backchannel": "tab:purple"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`, or a model folder of `vapmodel export --format hf`")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    add_source_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="per-frame table: .parquet or .csv")
    parser.add_argument("--events", type=Path, default=None, metavar="FILE.json", help="predicted turn-taking moments")
    parser.add_argument("--png", type=Path, default=None, help="timeline picture of the outputs and moments")
    parser.add_argument("--annotations", type=Path, default=None, metavar="DIR",
                        help="NOVA, ELAN (.eaf) and Praat (.TextGrid) files of the outputs and moments (docs/interop.md)")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch CPU threads (default 1: a frame is many small operations, and more threads mostly wait on each other)")
    add_engine_arguments(parser)
    parser.add_argument("--no-progress", action="store_true")


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """The input options (shared with tools/stream_client.py): one of --audio, --manifest, --shards."""
    source = parser.add_argument_group("input (one of)")
    source.add_argument("--audio", type=existing_file, nargs="+", metavar="WAV",
                        help="one stereo file (A left, B right) or one file per speaker; any rate")  # fmt: skip
    source.add_argument("--video", type=existing_file, nargs=2, metavar=("A.mp4", "B.mp4"),
                        help="both speakers' videos (any frame rate; faces tracked live)")  # fmt: skip
    source.add_argument("--manifest", type=existing_file, help="a `dyadic` manifest (CSV/YAML/JSON)")
    source.add_argument("--shards", type=existing_dir, help="built shard directory (uses the stored crops)")
    source.add_argument("--session", help="session id in --shards or --manifest")


def run(args: argparse.Namespace) -> int:
    from vapmodel.predict import check_table_path, predict_source, write_table
    from vapmodel.predicted_events import moments_report, run_thresholds
    from vapmodel.reports import write_json
    from vapmodel.stream import StreamingError, load_predictor

    try:
        check_table_path(args.out)
        check_outputs({"--out": args.out, "--events": args.events, "--png": args.png},
                      {"--annotations": args.annotations}, inputs=[*(args.audio or ()), *(args.video or ())])  # fmt: skip
        source = frame_source(args)
        predictor = load_predictor(args.checkpoint, args.weights, args.threads, args.engine, args.providers)
        if source.cameras and predictor.build_config is None:
            raise CommandError(
                f"{args.checkpoint}: no build_config.json in the run or its shards, so the face tracker's "
                "detector and crop are unknown: copy the shards' build_config.json into the run directory"
            )
        for warning in source.warnings:
            print(f"warning: {warning}")
        table = predict_source(predictor, source, progress=not args.no_progress)
    except StreamingError as error:  # the run's streaming setup, named by its folder
        raise CommandError(f"{args.checkpoint}: {error}") from None
    write_table(table, args.out)
    print(f"{len(table)} frames ({len(table) / table.frame_hz:.1f} s) of {source.name}: {args.out}")
    report = None
    if args.events or args.png or args.annotations:
        report = moments_report(table, *run_thresholds(args.checkpoint))
    if args.events:
        write_json(args.events, report)
        print(f"events: {args.events} ({', '.join(f'{k} {v}' for k, v in report['counts'].items())}; "
              f"thresholds {report['thresholds_from']})")  # fmt: skip
    if args.png:
        draw_timeline(table, report, source.name, args.png)
        print(f"timeline: {args.png}")
    if args.annotations:
        from vapmodel.prediction_annotations import write_prediction_annotations

        paths = write_prediction_annotations(args.annotations, table, report, source.name, source.roles, source.media)
        print(f"annotations: {len(paths)} files in {args.annotations} (NOVA, ELAN, Praat)")
    return 0


def frame_source(args: argparse.Namespace):
    """The input named by the arguments (exactly one of --audio, --manifest, --shards)."""
    from vapmodel.predict import manifest_source, recording_source, shard_source

    if args.video and not args.audio:
        raise CommandError("--video goes with --audio (the videos' sound is not read)")
    given = [flag for flag in ("audio", "manifest", "shards") if getattr(args, flag)]
    if len(given) != 1:
        raise CommandError("give one input: --audio A.wav [B.wav] [--video A.mp4 B.mp4], --manifest M, or --shards DIR --session ID")
    if args.audio:
        return recording_source(args.audio, args.video or ())
    if args.manifest:
        return manifest_source(args.manifest, args.session)
    if not args.session:
        raise CommandError(f"--shards {args.shards} needs --session ID (see `vapdata inspect {args.shards}`)")
    return shard_source(args.shards, args.session)


def draw_timeline(table, report: dict, title: str, out: Path) -> None:
    """p_now, p_future and VA of both speakers over time, the predicted moments marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vapmodel.reports import write_png

    t = np.arange(len(table)) / table.frame_hz
    width = float(np.clip(t[-1] / 4 if len(t) else 8.0, 8.0, 40.0))
    fig, axes = plt.subplots(3, 1, figsize=(width, 6), sharex=True)
    labelled: set[str] = set()
    for event in report["events"]:
        kind = event["type"]
        if kind in MOMENT_COLOURS:
            axes[0].axvline(event["time_s"], color=MOMENT_COLOURS[kind], lw=0.8, alpha=0.7,
                            label=None if kind in labelled else kind)  # fmt: skip
            labelled.add(kind)
    for ax, name in zip(axes, ("va", "p_now", "p_future")):
        values = getattr(table, name)
        ax.plot(t, values[:, 0], lw=0.8, label=f"{name} A")
        ax.plot(t, values[:, 1], lw=0.8, label=f"{name} B")
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.set_ylim(0, 1)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    axes[0].set_title(f"{title}: model outputs and predicted moments", fontsize=9)
    axes[-1].set_xlabel("time (s)")
    write_png(fig, out)
