"""Screenshot of the live page (docs/live.md) on a synthetic session, as two devices in a room.

    python tools/page_screenshot.py --checkpoint runs/demo --corpus demo/corpus --session 029 \
        --start 24 --duration 14 --out docs/img/live-page.png

Each speaker's video and audio of the session excerpt become the fake camera and
microphone (Y4M and WAV) of its own headless chromium (the system one, through
playwright); the two pages join one room of a `vapmodel serve --ui` server on this
machine (`vapmodel serve --ui` itself), and the screenshot is taken of speaker A's page
``--duration`` seconds into the excerpt minus one second. The PNG is reduced to 256
colours to stay small. Prints the room's frame offset between the two devices (their
pages start a few frames apart) and its late-frame counters.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import soundfile as sf

from vapdata.constants import FRAME_HZ

FAKE_RATE = 48000


def fake_media(video: Path, audio: Path, folder: Path, start: float = 0.0, duration: float | None = None) -> tuple[Path, Path]:
    """A recording (or its excerpt) as chromium's fake camera (Y4M, 4:2:0, 25 fps) and
    microphone (mono 16-bit WAV).

    A video at another rate is resampled to 25 fps by time: output frame k (at k / 25 s)
    is the source frame showing at that time. ``audio`` may be the same file (any rate,
    mixed to mono).
    """
    y4m, wav = folder / f"{video.stem}.y4m", folder / f"{video.stem}.wav"
    first = round(start * FRAME_HZ)
    last = None if duration is None else first + round(duration * FRAME_HZ)
    with av.open(str(video)) as source, av.open(str(y4m), "w", format="yuv4mpegpipe") as target:
        stream = source.streams.video[0]
        out = target.add_stream("rawvideo", rate=FRAME_HZ)
        out.width, out.height, out.pix_fmt = stream.codec_context.width, stream.codec_context.height, "yuv420p"
        for index, frame in frames_at_25_fps(source.decode(stream), float(stream.average_rate)):
            if last is not None and index >= last:
                break  # the excerpt is written: decode no further
            if index >= first:
                picture = frame.reformat(format="yuv420p")
                picture.pts, picture.time_base = index - first, Fraction(1, FRAME_HZ)
                for packet in out.encode(picture):
                    target.mux(packet)
        for packet in out.encode():
            target.mux(packet)
    with av.open(str(audio)) as source:
        resampler = av.AudioResampler(format="s16", layout="mono", rate=FAKE_RATE)
        samples = np.concatenate([part.to_ndarray().reshape(-1) for frame in source.decode(source.streams.audio[0])
                                  for part in resampler.resample(frame)])  # fmt: skip
    end = None if duration is None else round((start + duration) * FAKE_RATE)
    sf.write(wav, samples[round(start * FAKE_RATE) : end], FAKE_RATE, subtype="PCM_16")
    return y4m, wav


def frames_at_25_fps(frames: Iterator[av.VideoFrame], rate: float) -> Iterator[tuple[int, av.VideoFrame]]:
    """(25 fps frame index, the source frame on screen at its time) from frames at ``rate`` fps."""
    index = 0
    for number, frame in enumerate(frames):
        shown_until = (number + 1) / rate  # the source frame's end, by its number: decoders' pts may start late
        while index / FRAME_HZ < shown_until - 1e-9:
            yield index, frame
            index += 1


@contextmanager
def live_page_server(checkpoint: Path) -> Iterator[str]:
    """`vapmodel serve --checkpoint RUN --ui` on a free loopback port; yields the page's URL."""
    command = [sys.executable, "-m", "vapmodel.cli", "serve", "--checkpoint", str(checkpoint), "--port", "0", "--ui", "-q"]
    server = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        for line in server.stdout:  # "serving MM-VAP on ws://...", then "live page on http://HOST:PORT/"
            if line.startswith("live page on "):
                yield line.split()[3].rstrip("/")
                return
        sys.exit(f"vapmodel serve stopped (exit {server.wait()})")
    finally:
        server.terminate()
        server.wait(10)


def launch(playwright, media: tuple[Path, Path]):
    y4m, wav = media
    return playwright.chromium.launch(executable_path=shutil.which("chromium"), headless=True, args=[
        "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
        f"--use-file-for-fake-video-capture={y4m}", f"--use-file-for-fake-audio-capture={wav}",
        "--autoplay-policy=no-user-gesture-required", "--no-sandbox",
    ])  # fmt: skip


def main() -> None:
    from PIL import Image
    from playwright.sync_api import sync_playwright

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--corpus", type=Path, required=True, help="a `vapdata synth` corpus (NoXi layout A)")
    parser.add_argument("--session", required=True, help="its session number, e.g. 029")
    parser.add_argument("--start", type=float, default=0.0, help="excerpt start, seconds")
    parser.add_argument("--duration", type=float, default=14.0, help="excerpt length, seconds")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    (folder,) = args.corpus.glob(f"{args.session}_*")
    with tempfile.TemporaryDirectory() as tmp, live_page_server(args.checkpoint) as url, sync_playwright() as playwright:
        media = [fake_media(folder / f"{role}.video.mp4", folder / f"{role}.audio.wav", Path(tmp), args.start, args.duration)
                 for role in ("expert", "novice")]  # fmt: skip
        browsers = [launch(playwright, m) for m in media]
        pages = []
        for browser, key in zip(browsers, "ab"):
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            page.goto(f"{url}/?room=demo&speaker={key}&{key}=camera")
            page.wait_for_selector(f"#source-{key} option[value=camera]", state="attached")
            pages.append(page)
        for page in pages:
            page.click("#start")
        time.sleep(args.duration - 1.0)
        pages[0].screenshot(path=str(args.out))
        seqs = [dict(p.evaluate("window.vapPage.display.history.map(a => [a.frame, a.seq])")) for p in pages]
        room = pages[0].evaluate("window.vapPage.display.room")
        frames = [int(p.evaluate("document.body.dataset.frames")) for p in pages]
        for browser in browsers:
            browser.close()
    Image.open(args.out).convert("RGB").quantize(256).save(args.out, optimize=True)
    common = [f for f in seqs[0] if f in seqs[1] and seqs[0][f] is not None and seqs[1][f] is not None]
    offset = seqs[0][common[-1]] - seqs[1][common[-1]] if common else None
    print(f"{args.out}: {args.out.stat().st_size // 1024} kB; frames answered {frames}; room {room}; "
          f"A's frames ahead of B's in the room stream: {offset} (the two pages started that many frames apart)")

if __name__ == "__main__":
    main()
