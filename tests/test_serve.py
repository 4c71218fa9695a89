"""`vapmodel serve`: protocol, equality with `vapmodel predict`, and every safety limit.

The server runs on 127.0.0.1 on an ephemeral port in a background thread; every client
call has a timeout, so a broken server fails a test instead of hanging it.
"""

from __future__ import annotations

import gc
import json
import select
import socket
import subprocess
import sys
import time
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest
import soundfile as sf
from helpers import write_synth_recording, write_test_shards, write_tiny_run
from live_server import (
    TIMEOUT,
    EchoPredictor,
    answers,
    client,
    frame_bytes,
    hello_of,
    replies_until_closed,
    running_server,
    send_until_closed,
    stream_client_main,
    wait_until,
)
from websockets.exceptions import ConnectionClosed, InvalidStatus

from vapdata.constants import CROP_SIZE, SAMPLES_PER_FRAME
from vapmodel.cli import main
from vapmodel.frames import FrameInput
from vapmodel.predict import predict_source, read_table, recording_source, shard_source
from vapmodel.protocol import (
    ProtocolError,
    audio_to_pcm16,
    decode_frame,
    encode_frame,
    encode_picture,
    pcm16_to_audio,
)
from vapmodel.serve import (
    RateLimiter,
    ServeError,
    ServerLimits,
    check_binding,
    is_loopback,
)
from vapmodel.stream import StreamingPredictor

TINY = ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"]


# --- the wire format ----------------------------------------------------------------------


def test_pcm16_round_trip_is_exact_for_16_bit_audio() -> None:
    audio = np.random.default_rng(0).integers(-32768, 32767, (2, SAMPLES_PER_FRAME)) / 32768
    np.testing.assert_array_equal(pcm16_to_audio(audio_to_pcm16(audio)), audio.astype(np.float32))


def test_frames_with_crops_and_camera_pictures_decode_to_what_was_sent() -> None:
    rng = np.random.default_rng(0)
    audio = (rng.integers(-3000, 3000, (2, SAMPLES_PER_FRAME)) / 32768).astype(np.float32)
    faces = rng.integers(0, 255, (2, CROP_SIZE, CROP_SIZE), dtype=np.uint8)
    mask = np.array([True, False])
    for encode_crops in (False, True):
        seq, frame = decode_frame(encode_frame(7, FrameInput(audio, faces, mask), ".png", encode_crops))
        assert seq == 7
        np.testing.assert_array_equal(frame.audio, audio)
        np.testing.assert_array_equal(frame.mask, mask)
        np.testing.assert_array_equal(frame.faces[0], faces[0])
    camera = rng.integers(0, 255, (72, 128), dtype=np.uint8)
    _, frame = decode_frame(encode_frame(1, FrameInput(audio, frames=(camera, None))))
    np.testing.assert_array_equal(frame.frames[0], camera)  # gray PNG stays gray, lossless
    assert frame.frames[1] is None


@pytest.mark.parametrize(
    "data",
    [b"", b"XXXX" + bytes(3000), frame_bytes(0)[:-1], frame_bytes(0) + b"\0",
     frame_bytes(0)[:4] + bytes([9]) + frame_bytes(0)[5:],
     frame_bytes(0, frames=(np.zeros((8, 8), np.uint8), None))[:-5],
     frame_bytes(0)[:4] + bytes([3]) + frame_bytes(0)[5:] + bytes([4, 0, 0, 0, 0, 0, 0, 0]) + b"nope"],
)
def test_malformed_frames_raise_protocol_errors(data: bytes) -> None:
    with pytest.raises(ProtocolError):
        decode_frame(data)


# --- equality with predict -------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_run(tmp_path_factory.mktemp("run"), TINY, build_config={"detector": "haar", "crop": "talknet"})


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("shards")
    write_test_shards(folder, {"synth/s1": (150, "en")})
    return folder


def test_stream_client_receives_what_predict_computes(run_dir: Path, shards: Path, tmp_path: Path) -> None:
    base = StreamingPredictor.from_run(run_dir)
    expected = predict_source(base, shard_source(shards, "synth/s1"), progress=False)
    limits = ServerLimits(max_fps=2000.0, burst_frames=100, max_pending=20)
    out = tmp_path / "client.parquet"
    with running_server(lambda: StreamingPredictor(base.model), limits) as (_, url):
        args = ["--url", url, "--shards", str(shards), "--session", "synth/s1", "--out", str(out), "--fast"]
        assert stream_client_main()(args) == 0
    received = read_table(out)
    assert len(received) == len(expected) == 150
    for name in ("p_now", "p_future", "va"):
        np.testing.assert_allclose(getattr(received, name), getattr(expected, name), atol=1e-5)
    np.testing.assert_array_equal(received.face, expected.face)


def test_camera_frames_streamed_as_png_give_what_predict_gives_on_the_videos(run_dir: Path, tmp_path: Path) -> None:
    recording = write_synth_recording(tmp_path, minutes=0.06)
    audio, video = [str(recording[f"audio_{k}"]) for k in "ab"], [str(recording[f"video_{k}"]) for k in "ab"]
    base = StreamingPredictor.from_run(run_dir)
    expected = predict_source(base, recording_source(audio, video), progress=False)
    limits = ServerLimits(max_fps=2000.0, burst_frames=100, max_pending=20)
    out = tmp_path / "client.csv"
    with running_server(base.new_stream, limits) as (_, url):
        args = ["--url", url, "--audio", *audio, "--video", *video, "--picture", "png", "--out", str(out), "--fast"]
        assert stream_client_main()(args) == 0
    received = read_table(out)
    assert len(received) == len(expected) > 80 and received.face.mean() > 0.9
    np.testing.assert_allclose(received.p_now, expected.p_now, atol=1e-5)
    np.testing.assert_allclose(received.p_future, expected.p_future, atol=1e-5)
    np.testing.assert_array_equal(received.face, expected.face)


def test_stream_client_keeps_real_time_pace(tmp_path: Path) -> None:
    audio = np.zeros((SAMPLES_PER_FRAME * 20, 2), np.float32)  # 20 frames: 0.8 s
    sf.write(tmp_path / "a.wav", audio, 16000, subtype="PCM_16")
    with running_server(EchoPredictor) as (_, url):
        start = time.monotonic()
        assert stream_client_main()(["--url", url, "--audio", str(tmp_path / "a.wav"), "--out", str(tmp_path / "a.csv")]) == 0
        elapsed = time.monotonic() - start
    assert 0.7 < elapsed < 5.0 and len(read_table(tmp_path / "a.csv")) == 20


def test_each_client_has_its_own_stream(run_dir: Path) -> None:
    base = StreamingPredictor.from_run(run_dir)
    rng = np.random.default_rng(0)
    audio = (rng.integers(-4000, 4000, (20, 2, SAMPLES_PER_FRAME)) / 32768).astype(np.float32)
    expected = [base.step(a) for a in audio]
    with running_server(lambda: StreamingPredictor(base.model)) as (server, url), client(url) as one, client(url) as two:
        hello_of(one), hello_of(two)
        for seq, a in enumerate(audio):  # interleaved: a shared state would mix the streams
            one.send(encode_frame(seq, FrameInput(a)))
            two.send(encode_frame(seq, FrameInput(a)))
        got_one, got_two = answers(one, 20), answers(two, 20)
        assert len(server.streams) == 2
    for want, a, b in zip(expected, got_one, got_two):
        assert a["frame"] == b["frame"] == want.frame
        np.testing.assert_allclose(a["p_now"], want.p_now, atol=1e-5)
        np.testing.assert_allclose(b["p_now"], want.p_now, atol=1e-5)


# --- robustness and safety -----------------------------------------------------------------


def test_malformed_messages_get_an_error_and_the_stream_goes_on() -> None:
    with running_server(EchoPredictor) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send(b"garbage")
        connection.send("not json")
        connection.send(json.dumps({"type": "launch"}))
        connection.send(frame_bytes(5))
        errors = answers(connection, 3)
        assert all(e["type"] == "error" and e["code"] == "bad_message" and not e["fatal"] for e in errors)
        (answer,) = answers(connection, 1)
        assert answer["type"] == "frame" and answer["seq"] == 5 and answer["frame"] == 0
        assert answer["p_now"] == pytest.approx([0.25, 0.25], abs=1e-4) and answer["latency_ms"] >= 0


def test_reset_starts_the_stream_again() -> None:
    with running_server(EchoPredictor) as (_, url), client(url) as connection:
        hello_of(connection)
        for seq in range(3):
            connection.send(frame_bytes(seq))
        connection.send(json.dumps({"type": "reset"}))
        connection.send(frame_bytes(3))
        replies = answers(connection, 5)
    assert [r.get("frame") for r in replies] == [0, 1, 2, 0, 0] and replies[3]["type"] == "reset"


def test_an_oversized_message_closes_the_connection() -> None:
    with running_server(EchoPredictor, ServerLimits(max_message_bytes=4096)) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send(frame_bytes(0, faces=np.zeros((2, CROP_SIZE, CROP_SIZE), np.uint8)))  # 27 kB
        with pytest.raises(ConnectionClosed) as closed:
            answers(connection, 2)
    assert closed.value.rcvd.code == 1009  # message too big


def test_a_too_fast_stream_gets_an_error_and_is_dropped() -> None:
    limits = ServerLimits(max_fps=25.0, burst_frames=5)
    with running_server(EchoPredictor, limits) as (server, url), client(url) as connection:
        hello_of(connection)
        send_until_closed(connection, [frame_bytes(seq) for seq in range(12)])
        replies, closed = replies_until_closed(connection)
        assert wait_until(lambda: not server.streams)
    assert replies[-1]["code"] == "too_fast" and replies[-1]["fatal"] and "messages/s" in replies[-1]["message"]
    assert sum(r["type"] == "frame" for r in replies) <= 5 and closed.rcvd.code == 1008


def test_frames_waiting_beyond_the_limit_are_refused_with_an_error() -> None:
    limits = ServerLimits(max_fps=1000.0, burst_frames=100, max_pending=3)
    with running_server(lambda: EchoPredictor(delay_s=0.2), limits) as (_, url), client(url) as connection:
        hello_of(connection)
        send_until_closed(connection, [frame_bytes(seq) for seq in range(10)])
        replies, closed = replies_until_closed(connection)
    assert replies[-1]["code"] == "too_fast" and "wait for the model" in replies[-1]["message"]
    assert sum(r["type"] == "frame" for r in replies) < 10 and closed.rcvd.code == 1008


def test_a_slow_client_does_not_stall_the_others() -> None:
    slow_first = iter([EchoPredictor(delay_s=2.0), EchoPredictor()])
    with running_server(lambda: next(slow_first)) as (_, url), client(url) as slow, client(url) as fast:
        hello_of(slow), hello_of(fast)
        slow.send(frame_bytes(0))  # its model step takes 2 s
        time.sleep(0.05)
        start = time.monotonic()
        for seq in range(5):
            fast.send(frame_bytes(seq))
        assert [a["seq"] for a in answers(fast, 5)] == list(range(5))
        assert time.monotonic() - start < 1.0
        assert answers(slow, 1)[0]["seq"] == 0


def test_the_number_of_clients_is_bounded() -> None:
    with running_server(EchoPredictor, ServerLimits(max_clients=1)) as (_, url), client(url) as first:
        hello_of(first)
        with client(url) as second:
            refusal = json.loads(second.recv(timeout=TIMEOUT))
            with pytest.raises(ConnectionClosed) as closed:
                second.recv(timeout=TIMEOUT)
        assert refusal["code"] == "server_full" and closed.value.rcvd.code == 1013
        first.send(frame_bytes(0))
        assert answers(first, 1)[0]["type"] == "frame"


def test_an_idle_client_is_disconnected() -> None:
    with running_server(EchoPredictor, ServerLimits(idle_timeout_s=0.3)) as (server, url), client(url) as connection:
        hello_of(connection)
        assert json.loads(connection.recv(timeout=TIMEOUT))["code"] == "idle"
        assert wait_until(lambda: not server.streams)


def test_a_client_that_vanishes_mid_stream_frees_its_state() -> None:
    made = []

    def tracked() -> EchoPredictor:
        predictor = EchoPredictor(delay_s=0.01)
        made.append(weakref.ref(predictor))
        return predictor

    with running_server(tracked) as (server, url):
        with client(url) as connection:
            hello_of(connection)
            for seq in range(5):
                connection.send(frame_bytes(seq))
            connection.socket.shutdown(socket.SHUT_RDWR)  # no closing handshake: the process died
        assert wait_until(lambda: not server.streams)

        def collected() -> bool:  # the handler's frame may still be unwinding on the server thread
            gc.collect()
            return made[0]() is None

        assert made and wait_until(collected)


def test_a_token_is_checked_on_connect() -> None:
    with running_server(EchoPredictor, token="s3cret") as (_, url):
        for headers in (None, {"Authorization": "Bearer wrong"}):
            with pytest.raises(InvalidStatus) as refused, client(url, additional_headers=headers):
                pass
            assert refused.value.response.status_code == 401
        with client(url, additional_headers={"Authorization": "Bearer s3cret"}) as connection:
            hello_of(connection)
        with client(url + "/?token=s3cret") as connection:
            hello_of(connection)


def test_listening_beyond_loopback_needs_a_token(run_dir: Path, capsys) -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20") and not is_loopback("robot.local")
    with pytest.raises(ServeError, match="--token"):
        check_binding("0.0.0.0", None)
    check_binding("0.0.0.0", "s3cret")
    assert main(["serve", "--checkpoint", str(run_dir), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--token" in err and len(err.splitlines()) == 1


def test_the_serve_command_starts_and_answers(run_dir: Path) -> None:
    command = [sys.executable, "-m", "vapmodel.cli", "serve", "--checkpoint", str(run_dir), "--port", "0", "-q"]
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([server.stdout], [], [], 120)  # imports are slow on a loaded CI box
        assert ready, "vapmodel serve printed nothing in 120 s"
        line = server.stdout.readline()  # "serving MM-VAP on ws://127.0.0.1:PORT (...)"
        assert line.startswith("serving MM-VAP on ws://127.0.0.1:"), line or server.stderr.read()
        url = line.split()[3]
        with client(url) as connection:
            hello = hello_of(connection)
            connection.send(frame_bytes(0))
            (answer,) = answers(connection, 1)
        assert hello["model"]["run"] == run_dir.name and hello["model"]["causal"]
        assert hello["model"]["training"] == "causal training"  # batch-statistics BatchNorm would say so
        assert answer["frame"] == 0 and len(answer["p_now"]) == 2
    finally:
        server.terminate()
        server.wait(TIMEOUT)


def test_the_hello_announces_rates_and_limits() -> None:
    limits = ServerLimits(max_fps=50.0)
    with running_server(EchoPredictor, limits) as (_, url), client(url) as connection:
        hello = hello_of(connection)
    assert hello["frame_hz"] == 25 and hello["samples_per_frame"] == SAMPLES_PER_FRAME
    assert hello["limits"]["max_fps"] == 50.0 and hello["protocol"] == 1


def test_camera_pictures_reach_the_predictor_decoded() -> None:
    seen = []

    class CameraPredictor(EchoPredictor):
        def step_frames(self, audio, frames):
            seen.append(frames)
            return self.step(audio, None, np.array([frames[0] is not None, frames[1] is not None]))

    camera = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    with running_server(CameraPredictor) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send(encode_frame(0, FrameInput(np.zeros((2, SAMPLES_PER_FRAME), np.float32), frames=(None, camera))))
        (answer,) = answers(connection, 1)
    assert answer["face"] == [False, True]
    assert seen[0][0] is None
    gray = cv2.cvtColor(camera, cv2.COLOR_BGR2GRAY).astype(int)
    assert np.abs(seen[0][1].astype(int) - gray).max() <= 1  # colour arrives as gray (decoder's rounding)
    assert encode_picture(camera, ".jpg")[:2] == b"\xff\xd8"


def test_the_rate_limit_is_a_token_bucket() -> None:
    now = [0.0]
    limiter = RateLimiter(rate=10.0, burst=3, clock=lambda: now[0])
    assert [limiter.allow() for _ in range(4)] == [True, True, True, False]  # the burst, then empty
    now[0] += 0.1  # one token back after 1 / rate
    assert limiter.allow() and not limiter.allow()
    now[0] += 10.0  # never more than the burst
    assert sum(limiter.allow() for _ in range(10)) == 3
