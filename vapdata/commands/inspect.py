"""`vapdata inspect SHARDS [--session S] [--png FILE]`: summary of a shard directory and a picture.

The summary comes from the index alone (hours, sessions, languages, face coverage, VA
and turn-taking event counts per language); the picture decodes one chunk: a contact
sheet of both speakers' face crops over their VA tracks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vapdata.align import describe_offsets
from vapdata.cliutil import CommandError, existing_dir, positive_float, positive_int
from vapdata.constants import FRAME_HZ, INDEX_NAME, SPEAKER_KEYS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", type=existing_dir, help=f"shard directory with {INDEX_NAME}")
    parser.add_argument("--session", default=None, help="only this session (and the picture's)")
    parser.add_argument("--png", default=None, metavar="FILE", help="write a contact sheet")
    parser.add_argument("--start", type=float, default=0.0, help="picture start (session seconds)")
    parser.add_argument("--seconds", type=positive_float, default=20.0, help="picture length")
    parser.add_argument("--faces", type=positive_int, default=10, help="face crops per speaker")


def format_summary(entries) -> str:
    from vapdata.index import language_summary

    lines = [f"{len(entries)} sessions, {sum(e.hours for e in entries):.2f} h, "
             f"{sum(e.n_samples for e in entries)} samples, "
             f"{sum(len(e.shards) for e in entries)} shards, "
             f"{sum(s.bytes for e in entries for s in e.shards) / 1e6:.1f} MB"]
    for language, row in language_summary(entries).items():
        speech = np.mean(row["speech"], axis=0) if row["speech"] else np.zeros(2)
        coverage = row["coverage"] or [0.0]
        events = ", ".join(f"{k} {v}" for k, v in row["events"].items())
        lines += [
            f"[{language}] {row['sessions']} sessions, {row['hours']:.2f} h",
            f"  faces: mean coverage {np.mean(coverage):.1%}, lowest {np.min(coverage):.1%}",
            f"  VA: speech A {speech[0]:.1%}, B {speech[1]:.1%}, "
            f"overlap {row['overlap'] / 3600 / max(row['hours'], 1e-9):.1%} of the time",
            f"  events: {events}",
        ]
    for entry in entries:
        offsets = describe_offsets(entry.av_offsets, SPEAKER_KEYS)
        lines.append(f"  {entry.id}: {entry.duration_s / 60:.1f} min, VA {entry.va_source}, "
                     f"faces {', '.join(f'{c:.0%}' for c in entry.face_coverage)}, {offsets}")
    return "\n".join(lines)


def draw_contact_sheet(chunk, path: str, start_s: float, seconds: float, n_faces: int) -> None:
    """Face crops of both speakers at evenly spaced frames above the two VA tracks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = max(0, int(round((start_s - chunk.meta.start_s) * FRAME_HZ)))
    last = min(chunk.n_frames, first + int(seconds * FRAME_HZ))
    picks = np.linspace(first, last - 1, n_faces).astype(int)
    figure = plt.figure(figsize=(1.2 * n_faces, 4.2))
    grid = figure.add_gridspec(3, n_faces, height_ratios=[1, 1, 1.1])
    for row, name in enumerate(("A", "B")):
        for column, frame in enumerate(picks):
            axis = figure.add_subplot(grid[row, column])
            axis.imshow(chunk.faces[row, frame], cmap="gray", vmin=0, vmax=255)
            axis.set_xticks([])
            axis.set_yticks([])
            if not chunk.mask[frame, row]:
                axis.set_title("no face", fontsize=7, color="red")
            if column == 0:
                axis.set_ylabel(name)
    times = chunk.meta.start_s + np.arange(first, last) / FRAME_HZ
    axis = figure.add_subplot(grid[2, :])
    axis.fill_between(times, 1.1, 1.1 + chunk.va[first:last, 0], step="post", label="VA A")
    axis.fill_between(times, 0, chunk.va[first:last, 1], step="post", label="VA B")
    axis.vlines(chunk.meta.start_s + picks / FRAME_HZ, 0, 2.1, colors="k", linewidth=0.5)
    axis.set_yticks([0.5, 1.6], ["B", "A"])
    axis.set_xlabel("session time (s)")
    axis.set_xlim(times[0], times[-1])
    figure.suptitle(f"{chunk.meta.session} chunk {chunk.meta.chunk_index}", fontsize=9)
    figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(figure)


def run(args: argparse.Namespace) -> int:
    from vapdata.index import read_index
    from vapdata.shards import chunk_at

    if args.png and not Path(args.png).resolve().parent.is_dir():
        raise CommandError(f"--png {args.png}: folder {Path(args.png).parent} does not exist; create it first")
    entries = read_index(args.shards)
    if args.session:
        entries = [e for e in entries if e.id == args.session]
        if not entries:
            raise CommandError(f"--session {args.session!r} is not in {args.shards}/{INDEX_NAME}")
    if not entries:
        raise CommandError(f"{args.shards}/{INDEX_NAME} lists no sessions: build some first")
    print(format_summary(entries))
    if args.png:
        chunk = chunk_at(args.shards, entries[0].shards, args.start)
        draw_contact_sheet(chunk, args.png, args.start, args.seconds, args.faces)
        print(f"contact sheet of {entries[0].id} written to {args.png}")
    return 0
