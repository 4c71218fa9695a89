"""Benchmark `vapdata build` against the decode-only floor (not a test).

    python tools/bench_build.py [--minutes 1] [--height 1080] [--corpus DIR] [--profile FILE]
    python tools/bench_build.py --root CORPUS          # the first NoXi session of a corpus

Generates one synthetic NoXi session (layout A) with videos of the asked size (NoXi is
1920x1080 at 25 fps; ``--height 1080`` gives 1920x1080), or takes a corpus folder, then
prints side by side: time to decode both videos onto the 25 fps timeline (the floor any
build pays), full build time, their ratio, x real time, peak memory of each (its own
process, so the numbers do not mix) and shard bytes per hour of session. ``--corpus``
keeps the generated corpus there and reuses it on the next run (1080p generation takes
minutes); ``--profile`` writes cProfile statistics of the full build.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import resource
import tempfile
import time
from pathlib import Path


def _decode_only(root: str, queue) -> None:
    from vapdata.corpora import discover
    from vapdata.media.video import TimelineStream

    (session,) = discover("noxi", root)[:1]
    started = time.perf_counter()
    frames = 0
    for speaker in session.speakers:
        for _ in TimelineStream(speaker.video, fps=25.0, gray=True):
            frames += 1
    queue.put({"seconds": time.perf_counter() - started, "frames": frames, **_peak()})


def _full_build(root: str, out: str, profile: str | None, queue) -> None:
    from vapdata.build import BuildConfig, build_corpus
    from vapdata.corpora import discover

    sessions = discover("noxi", root)[:1]
    config = BuildConfig()
    started = time.perf_counter()
    if profile:
        import cProfile

        with cProfile.Profile() as profiler:
            outcome = build_corpus(sessions, out, config, progress=False)
        profiler.dump_stats(profile)
    else:
        outcome = build_corpus(sessions, out, config, progress=False)
    seconds = time.perf_counter() - started
    record = outcome.records[0]
    queue.put({"seconds": seconds, "status": record["status"], "bytes": record.get("bytes", 0),
               "duration_s": record.get("timeline", {}).get("duration_s", 0.0),
               "reason": record.get("reason"), **_peak()})


def _peak() -> dict:
    """Peak resident memory and CPU seconds (all threads) of this process.

    VmHWM, unlike ru_maxrss, is not inherited from the parent across exec, so the
    generator's memory does not count. CPU time is what a loaded machine distorts least,
    and what a ``-j N`` build with every core busy pays.
    """
    usage = resource.getrusage(resource.RUSAGE_SELF)
    out = {"cpu_s": usage.ru_utime + usage.ru_stime, "peak_mb": usage.ru_maxrss / 1024}
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            out["peak_mb"] = int(line.split()[1]) / 1024
    return out


def _in_process(target, *args) -> dict:
    """Run ``target`` in a fresh process so its peak memory is its own."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=target, args=(*args, queue))
    process.start()
    result = queue.get()
    process.join()
    return result


def _synthesize(root: Path, minutes: float, height: int) -> None:
    """One layout-A synthetic session with 16:9 video ``height`` pixels high (unless cached)."""
    from vapdata.synth import SynthConfig, synthesize_corpus

    if (root / "synth.json").is_file():
        return
    width = 320 * height // 240 if height == 240 else 2 * round(height * 16 / 9 / 2)
    config = SynthConfig(width=width, height=height)
    synthesize_corpus(root, sessions=1, minutes=minutes, layout="A", seed=0, drop_file=False,
                      config=config, progress=True)


def _video_summary(root: str) -> str:
    from vapdata.corpora import discover
    from vapdata.media.video import probe_video

    (session,) = discover("noxi", root)[:1]
    info = probe_video(session.speakers[0].video)
    megabits = Path(info.path).stat().st_size * 8 / info.duration_s / 1e6
    return f"{info.width}x{info.height} {info.codec} {info.fps:g} fps, {megabits:.2f} Mbit/s"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0, help="synthetic session length")
    parser.add_argument("--height", type=int, default=240,
                        help="synthetic video height: 240 (320x240) or e.g. 1080 (1920x1080)")
    parser.add_argument("--root", default=None, help="a corpus folder instead (first session)")
    parser.add_argument("--corpus", default=None, help="keep/reuse the generated corpus here")
    parser.add_argument("--profile", default=None, help="write cProfile stats of the build here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root
        if root is None:
            root = args.corpus or str(Path(tmp) / "corpus")
            _synthesize(Path(root), args.minutes, args.height)
        decode = _in_process(_decode_only, root)
        build = _in_process(_full_build, root, str(Path(tmp) / "shards"), args.profile)
    if build["status"] != "ok":
        raise SystemExit(f"build failed: {build['reason']}")
    hours = build["duration_s"] / 3600
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"session: {build['duration_s']:.1f} s, {_video_summary(root)}, "
          f"{decode['frames']} video frames decoded")
    print(f"{'':22}{'decode only':>14}{'full build':>14}")
    print(f"{'seconds':22}{decode['seconds']:14.2f}{build['seconds']:14.2f}")
    print(f"{'CPU seconds':22}{decode['cpu_s']:14.2f}{build['cpu_s']:14.2f}")
    print(f"{'x real time':22}{build['duration_s'] / decode['seconds']:14.2f}"
          f"{build['duration_s'] / build['seconds']:14.2f}")
    print(f"{'peak memory (MB)':22}{decode['peak_mb']:14.0f}{build['peak_mb']:14.0f}")
    print(f"build / decode ratio: {build['seconds'] / decode['seconds']:.2f} (wall), "
          f"{build['cpu_s'] / decode['cpu_s']:.2f} (CPU)")
    print(f"shard bytes per session hour: {build['bytes'] / hours / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
