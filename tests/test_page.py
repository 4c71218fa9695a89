"""The live page of `vapmodel serve --ui` in a real browser (Debian's chromium, driven by playwright).

Camera and microphone are faked from real GRID clips (y4m and wav files made here with
PyAV and soundfile). The browser tests are marked ``browser`` (``pytest -m browser``) and
skip without chromium, playwright or the fixtures.
"""

from __future__ import annotations

import re
import shutil
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from helpers import tool_module, write_tiny_run
from live_server import TIMEOUT, client, serving

from vapmodel.live_page import CONTENT_SECURITY_POLICY, PageServer
from vapmodel.predicted_events import MomentTracker
from vapmodel.serve import ServerLimits
from vapmodel.stream import StreamingPredictor

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
THRESHOLDS = dict.fromkeys(("shift_hold", "short_long", "shift_prediction", "backchannel_prediction"), 0.5)


@contextmanager
def page_server(run_dir: Path, token: str | None = None) -> Iterator[str]:
    """A PageServer with the page, the tiny run's model and moments, in a background thread; yields its http URL."""
    base = StreamingPredictor.from_run(run_dir)
    server = PageServer(base.new_stream, ServerLimits(max_clients=4), token, workers=2,
                        info={"model": {"run": run_dir.name}}, new_moments=lambda: MomentTracker(THRESHOLDS, 25),
                        ui=True)  # fmt: skip
    with serving(server, start_timeout=60) as port:
        yield f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    overrides = ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"]
    return write_tiny_run(tmp_path_factory.mktemp("run"), overrides, build_config={"detector": "haar", "crop": "talknet"})


# --- without a browser: the files, their headers, the token -----------------------------------


def test_the_page_files_come_with_a_content_security_policy(run_dir: Path) -> None:
    with page_server(run_dir) as url:
        for name, kind in (("/", "text/html"), ("/page.js", "text/javascript"), ("/capture-worklet.js", "text/javascript"),
                           ("/resample.js", "text/javascript"), ("/page.css", "text/css")):  # fmt: skip
            with urllib.request.urlopen(url + name, timeout=TIMEOUT) as response:
                assert response.status == 200 and response.headers["Content-Type"].startswith(kind)
                assert response.headers["Content-Security-Policy"] == CONTENT_SECURITY_POLICY
                assert response.headers["X-Content-Type-Options"] == "nosniff"
                body = response.read().decode()
            assert not re.search(r"(https?|wss?)://\w", body), name  # no address of another host in the page
        for missing in ("/nope.js", "/../pyproject.toml", "/%2e%2e/serve.py"):
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(url + missing, timeout=TIMEOUT)
            assert refused.value.code == 404


def test_the_page_is_public_but_its_streams_need_the_token(run_dir: Path) -> None:
    from websockets.exceptions import InvalidStatus

    with page_server(run_dir, token="s3cret") as url:
        with urllib.request.urlopen(url + "/", timeout=TIMEOUT) as response:
            assert response.status == 200  # the page holds no secret
        ws = url.replace("http://", "ws://")
        with pytest.raises(InvalidStatus) as refused, client(ws + "/?room=r&speaker=a"):
            pass
        assert refused.value.response.status_code == 401
        with client(ws + "/?room=r&speaker=a&token=s3cret") as connection:
            assert '"room"' in connection.recv(timeout=TIMEOUT)


# --- in chromium -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fake_media(grid_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> list[tuple[Path, Path]]:
    """(y4m, wav) fake camera and microphone files from two real GRID clips."""
    folder = tmp_path_factory.mktemp("media")
    clips = sorted(grid_dir.glob("*.mpg"))[:2]
    if len(clips) < 2:
        pytest.skip("fixtures/grid needs two clips")
    return [tool_module("page_screenshot").fake_media(clip, clip, folder) for clip in clips]


def test_a_30_fps_recording_becomes_a_25_fps_fake_camera_by_time() -> None:
    """Frame k of the fake camera (at k / 25 s) is the source frame showing then."""
    frames = list(tool_module("page_screenshot").frames_at_25_fps(iter(range(30)), 30.0))
    assert len(frames) == 25 and [i for i, _ in frames] == list(range(25))
    assert all(source == int(k / 25 * 30) for k, source in frames)
    assert [source for _, source in tool_module("page_screenshot").frames_at_25_fps(iter(range(5)), 25.0)] == list(range(5))


@pytest.fixture(scope="module")
def playwright():
    if CHROMIUM is None:
        pytest.skip("no chromium on PATH (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as driver:
        yield driver


@contextmanager
def browser_with(playwright, media: tuple[Path, Path]):
    """Chromium (headless, the system one: nothing downloaded) whose camera and microphone play ``media``."""
    y4m, wav = media
    browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
        "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
        f"--use-file-for-fake-video-capture={y4m}", f"--use-file-for-fake-audio-capture={wav}",
        "--autoplay-policy=no-user-gesture-required", "--no-sandbox",
    ])  # fmt: skip
    try:
        yield browser
    finally:
        browser.close()


def open_page(browser, url: str, origin: str) -> tuple[object, list[str], list[str]]:
    """A page at ``url``; the uncaught errors and the requests to other origins are collected."""
    page = browser.new_page(viewport={"width": 1280, "height": 860})
    errors: list[str] = []
    elsewhere: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("request", lambda request: None if request.url.startswith((origin, "data:", "blob:")) else elsewhere.append(request.url))
    page.goto(url)
    return page, errors, elsewhere


def frames_of(page) -> dict[str, str]:
    """The page's testing hooks: data-status, data-frames, data-face-a-frames, data-face-b-frames."""
    return page.evaluate("({...document.body.dataset})")


def wait_for_frames(page, frames: int, timeout_s: float = 25.0) -> None:
    """Wait until the page has ``frames`` answers; else fail saying how far it got and what it shows."""
    try:
        page.wait_for_function(f"() => Number(document.body.dataset.frames) >= {frames}", timeout=timeout_s * 1000)
    except Exception as error:  # playwright's TimeoutError
        shown = page.evaluate("document.querySelector('#message').textContent + ' | ' + document.querySelector('#counters').innerText")
        raise AssertionError(f"{frames} answered frames not reached in {timeout_s:g} s: {frames_of(page)}; page: {shown}") from error


@pytest.mark.browser
@pytest.mark.fixtures
def test_the_page_streams_a_real_face_from_the_camera(run_dir: Path, fake_media, playwright) -> None:
    with page_server(run_dir) as url, browser_with(playwright, fake_media[0]) as browser:
        page, errors, elsewhere = open_page(browser, f"{url}/?a=camera&b=none&start=1", url)
        wait_for_frames(page, 300)
        hooks = frames_of(page)
        resampled = page.evaluate(RESAMPLER_CHECK)
    frames, face_a = int(hooks["frames"]), int(hooks["faceAFrames"])
    assert hooks["status"] == "streaming" and not errors and not elsewhere
    assert face_a >= 0.8 * frames and int(hooks["faceBFrames"]) == 0
    assert resampled["gain"] == pytest.approx(1.0, abs=0.01) and resampled["error"] < 0.01
    assert resampled["alias_db"] < -40  # a 12 kHz tone (above 8 kHz) is filtered out, not folded to 4 kHz


# A 1 kHz and a 12 kHz tone at 48 kHz through the page's resampler to 16 kHz.
RESAMPLER_CHECK = """async () => {
  const { Resampler } = await import("/resample.js");
  const tone = (hz) => {
    const r = new Resampler(48000);
    const out = [];
    for (let block = 0; block < 375; block++) {
      const input = new Float32Array(128).map((_, i) => Math.sin(2 * Math.PI * hz * (block * 128 + i) / 48000));
      out.push(...r.push(input));
    }
    return out.slice(1000, 15000);
  };
  const low = tone(1000);
  let peak = 0, error = 0, best = 1e9, lag = 0;
  for (let d = 0; d < 40; d++) {  // the filter's delay, in output samples
    let e = 0;
    for (let n = 0; n < 2000; n++) e += Math.abs(low[n] - Math.sin(2 * Math.PI * 1000 * (n + 1000 - d) / 16000));
    if (e < best) { best = e; lag = d; }
  }
  for (let n = 0; n < low.length; n++) {
    peak = Math.max(peak, Math.abs(low[n]));
    error = Math.max(error, Math.abs(low[n] - Math.sin(2 * Math.PI * 1000 * (n + 1000 - lag) / 16000)));
  }
  const high = tone(12000);
  const rms = Math.sqrt(high.reduce((s, v) => s + v * v, 0) / high.length);
  return { gain: peak, error, alias_db: 20 * Math.log10(rms * Math.SQRT2) };
}"""


@pytest.mark.browser
@pytest.mark.fixtures
def test_two_devices_in_a_room_see_the_same_answers(run_dir: Path, fake_media, playwright) -> None:
    with page_server(run_dir) as url, browser_with(playwright, fake_media[0]) as one, browser_with(playwright, fake_media[1]) as two:
        page_a, errors_a, _ = open_page(one, f"{url}/?room=call&speaker=a&a=camera&start=1", url)
        wait_for_frames(page_a, 10)
        page_b, errors_b, _ = open_page(two, f"{url}/?room=call&speaker=b&b=camera&start=1", url)
        wait_for_frames(page_b, 150)
        answers = [p.evaluate("window.vapPage.display.history.map(a => [a.frame, a.p_now, a.p_future, a.va, a.face, a.seq])")
                   for p in (page_a, page_b)]  # fmt: skip
        room = page_b.evaluate("window.vapPage.display.room")
        hooks = [frames_of(p) for p in (page_a, page_b)]
    by_frame = [{a[0]: a[1:5] for a in side} for side in answers]
    common = sorted(set(by_frame[0]) & set(by_frame[1]))
    assert len(common) >= 100 and not errors_a and not errors_b
    assert all(by_frame[0][f] == by_frame[1][f] for f in common)  # the same frame numbers, the same answers
    assert room["present"] == [True, True]
    for seat, side in enumerate(answers):  # of the frames each device sent, most used its face
        faces = [a[4][seat] for a in side if a[5] is not None and a[0] in common]
        assert len(faces) >= 50 and np.mean(faces) >= 0.8, (seat, len(faces), np.mean(faces), room)
    assert all(h["status"] == "streaming" for h in hooks)
