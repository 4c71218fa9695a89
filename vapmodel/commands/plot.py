"""`vapmodel plot --checkpoint RUN --shards DIR --session S [--start T --seconds N] --out PNG`.

Both speakers' VA, p_now and p_future of one session over time (inference as
`vapmodel evaluate` runs it), with the turn-taking events marked.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, existing_dir, positive_float
from vapdata.constants import INDEX_NAME

EVENT_COLOURS = {"shift": "tab:green", "hold": "tab:red", "pred_shift": "tab:olive", "pred_hold": "tab:pink",
                 "long": "tab:cyan", "backchannel": "tab:purple", "pred_backchannel": "tab:orange"}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN")
    parser.add_argument("--shards", type=existing_dir, required=True)
    parser.add_argument("--session", required=True, help="session id, e.g. noxi/026")
    parser.add_argument("--start", type=float, default=0.0, help="first second to show")
    parser.add_argument("--seconds", type=positive_float, default=30.0, help="seconds to show")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--out", type=Path, default=None, help="PNG (default RUN/plot_<session>.png)")


def run(args: argparse.Namespace) -> int:
    from vapdata.events import extract_events
    from vapdata.index import read_index
    from vapmodel.commands.train import check_shards
    from vapmodel.evaluate import session_outputs
    from vapmodel.runs import load_run

    check_shards(args.shards, need_splits=False)
    entry = next((e for e in read_index(args.shards) if e.id == args.session), None)
    if entry is None:
        raise CommandError(f"session {args.session!r} is not in {args.shards}/{INDEX_NAME}; see `vapdata inspect`")
    model, config, _ = load_run(args.checkpoint, args.weights)
    hz = config.data.frame_hz
    output = next(session_outputs(model, config, args.shards, [entry], progress=False))
    events = extract_events(output.va, hz)
    out = args.out or args.checkpoint / f"plot_{entry.id.replace('/', '-')}.png"
    draw(output, events, hz, args.start, args.seconds, out, causal=model.causal)
    print(f"plot: {out}")
    return 0


def draw(output, events, hz: int, start_s: float, seconds: float, out: Path, causal: bool) -> None:
    """Three panels (VA, p_now, p_future) over [start_s, start_s + seconds), events shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vapmodel.reports import write_png

    lo = max(0, int(start_s * hz))
    hi = min(len(output.va), int((start_s + seconds) * hz))
    if hi <= lo:
        raise CommandError(f"--start {start_s} is past the end of the session ({len(output.va) / hz:.1f} s)")
    t = np.arange(lo, hi) / hz
    fig, axes = plt.subplots(3, 1, figsize=(12, 6), sharex=True)
    axes[0].fill_between(t, 0, output.va[lo:hi, 0], step="post", alpha=0.6, label="A speaks")
    axes[0].fill_between(t, 0, -output.va[lo:hi, 1].astype(float), step="post", alpha=0.6, label="B speaks")
    for ax, probs, name in ((axes[1], output.p_now, "p_now"), (axes[2], output.p_future, "p_future")):
        ax.plot(t, probs[lo:hi, 0], label=f"{name}(A)")
        ax.plot(t, probs[lo:hi, 1], label=f"{name}(B)")
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.set_ylim(0, 1)
    for kind, colour in EVENT_COLOURS.items():
        for n, (s, e, _speaker) in enumerate(events.get(kind, [])):
            if e > lo and s < hi:
                for ax in axes:
                    ax.axvspan(s / hz, e / hz, color=colour, alpha=0.25, label=kind if n == 0 and ax is axes[0] else None)
    for ax in axes:
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[0].set_title(f"{output.session} ({'causal' if causal else 'non-causal'} model)")
    axes[-1].set_xlabel("time (s)")
    write_png(fig, out)
