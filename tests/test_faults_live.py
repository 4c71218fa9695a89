"""Fault injection on the live path: picture bombs, abusive clients, malformed control
messages and headers, error ordering, idle time, drops in the log, and non-finite audio.

Every fault must give an error answer (or a warning that says what was repaired) while the
stream and the other clients go on; never a traceback, a wrong number or a stalled neighbour.
"""

from __future__ import annotations

import json
import logging
import select
import struct
import subprocess
import sys
import threading
import time
import zlib

import cv2
import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st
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
from vapdata.media.audio import AudioReader, repair_nonfinite
from vapmodel.frames import FrameInput
from vapmodel.protocol import (
    MAX_PICTURE_PIXELS,
    ProtocolError,
    audio_to_pcm16,
    control_message,
    decode_frame,
    encode_frame,
    encode_picture,
    picture_size,
)
from vapmodel.serve import ServerLimits

SILENCE = np.zeros((2, SAMPLES_PER_FRAME), np.float32)


def png_of_zeros(width: int, height: int) -> bytes:
    """A valid gray PNG of zeros, compressed row block by row block (never held in memory whole)."""
    packer = zlib.compressobj(9)
    rows = bytes(width + 1) * 500  # filter byte 0 + the row's pixels
    idat = b"".join(packer.compress(rows[: (width + 1) * min(500, height - y)]) for y in range(0, height, 500))
    idat += packer.flush()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)  # 8-bit gray
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def camera_message(seq: int, picture_a: bytes, picture_b: bytes = b"") -> bytes:
    """A kind-3 frame message carrying these encoded pictures as they are."""
    header = encode_frame(seq, FrameInput(SILENCE, frames=(None, None)))[: -struct.calcsize("<II")]  # kind 3
    return header + struct.pack("<II", len(picture_a), len(picture_b)) + picture_a + picture_b


@pytest.fixture(scope="module")
def bomb() -> bytes:
    """16000x16000 all-zero PNG: about 250 kB on the wire, 256 MB decoded."""
    return png_of_zeros(16000, 16000)


@pytest.fixture
def decoded(monkeypatch) -> list[tuple[int, int]]:
    """The (height, width) of every picture OpenCV decodes during the test."""
    shapes, imdecode = [], cv2.imdecode

    def spy(buffer, flags):
        image = imdecode(buffer, flags)
        shapes.append(None if image is None else image.shape[:2])
        return image

    monkeypatch.setattr(cv2, "imdecode", spy)
    return shapes


# --- picture bombs ----------------------------------------------------------------------


def test_a_picture_bomb_is_refused_from_its_header_before_decoding(bomb: bytes, decoded) -> None:
    assert len(bomb) < 300_000 and picture_size(bomb) == (16000, 16000)
    with pytest.raises(ProtocolError, match=r"camera A is 16000x16000 = 256000000 pixels; at most") as refused:
        decode_frame(camera_message(41, bomb))
    assert refused.value.seq == 41
    jpeg = bytearray(encode_picture(np.zeros((48, 64), np.uint8), ".jpg"))
    frame_header = jpeg.index(b"\xff\xc0")
    jpeg[frame_header + 5 : frame_header + 9] = struct.pack(">HH", 16000, 16000)  # the header lies
    with pytest.raises(ProtocolError, match=r"camera B is 16000x16000"):
        decode_frame(camera_message(0, b"", bytes(jpeg)))
    for other in (encode_picture(np.zeros((8, 8), np.uint8), ".bmp"), encode_picture(np.zeros((8, 8), np.uint8), ".tiff"), b"\xff\xd8junk"):
        with pytest.raises(ProtocolError, match="not a JPEG or PNG picture"):
            decode_frame(camera_message(0, other))
    crop_bomb = camera_message(0, png_of_zeros(4000, 4000))
    with pytest.raises(ProtocolError, match=f"crop A is 4000x4000, expected {CROP_SIZE}x{CROP_SIZE}"):
        decode_frame(crop_bomb[:4] + bytes([2]) + crop_bomb[5:])  # the same picture as an encoded crop
    assert decoded == []  # nothing was decoded
    ok = np.zeros((48, 64), np.uint8)
    _, frame = decode_frame(camera_message(1, encode_picture(ok), encode_picture(ok, ".jpg")))
    assert decoded == [(48, 64), (48, 64)] and frame.frames[0].shape == (48, 64)


@settings(max_examples=150, deadline=None)
@given(head=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR", b"\xff\xd8", b"\xff\xd8\xff\xc0"]),
       tail=st.binary(max_size=64))  # fmt: skip
def test_fuzzed_picture_headers_are_read_or_refused(head: bytes, tail: bytes) -> None:
    size = picture_size(head + tail)
    assert size is None or (len(size) == 2 and all(0 <= v < 2**32 for v in size))
    try:
        decode_frame(camera_message(5, head + tail), max_picture_pixels=64 * 64)
    except ProtocolError as error:
        assert error.seq == 5


def test_a_picture_bomb_gets_an_error_answer_and_the_stream_goes_on(bomb: bytes, decoded) -> None:
    with running_server(EchoPredictor) as (server, url), client(url) as connection:
        hello = hello_of(connection)
        assert hello["limits"]["max_picture_pixels"] == MAX_PICTURE_PIXELS
        connection.send(camera_message(7, bomb))
        connection.send(camera_message(8, encode_picture(np.zeros((48, 64), np.uint8))))
        error, answer = answers(connection, 2)
    assert error["type"] == "error" and error["code"] == "bad_message" and not error["fatal"]
    assert error["seq"] == 7 and "16000x16000" in error["message"]
    assert answer["type"] == "frame" and answer["seq"] == 8 and answer["face"] == [True, False]
    assert decoded == [(48, 64)]


def round_trips_ms(connection, message: bytes, n: int, period_s: float = 0.04) -> list[float]:
    """Send ``message`` every ``period_s`` (a real-time client) and time each answer."""
    times = []
    for _ in range(n):
        start = time.perf_counter()
        connection.send(message)
        assert json.loads(connection.recv(timeout=TIMEOUT))["type"] == "frame"
        elapsed = time.perf_counter() - start
        times.append(elapsed * 1000.0)
        time.sleep(max(0.0, period_s - elapsed))
    return times


def abuse(url: str, message: bytes, stop: threading.Event, sent: list[int]) -> None:
    """A client sending the biggest pictures the server accepts, lock-step, until ``stop``."""
    with client(url) as connection:
        hello_of(connection)
        while not stop.is_set():
            connection.send(message)
            assert json.loads(connection.recv(timeout=TIMEOUT))["type"] == "frame"
            sent.append(1)


def test_abusive_picture_clients_only_delay_themselves() -> None:
    """Two clients sending the largest accepted pictures lock-step beside a real-time client.

    Two workers, as on a 2-core machine: without a decode budget the two abusers keep
    both busy and every frame of the third waits for one of their decodes (about 100x
    its unloaded median round trip, measured with ``max_decode_share=100``); with it each
    abuser gets a tenth of a core.
    """
    side = 2000
    limits = ServerLimits(max_fps=1000.0, burst_frames=100, max_picture_pixels=side * side, max_decode_share=0.1)
    big = encode_picture(np.zeros((side, side), np.uint8))
    heavy = camera_message(0, big, big)
    light = camera_message(0, encode_picture(np.zeros((48, 64), np.uint8)))
    with running_server(EchoPredictor, limits, workers=2) as (_, url), client(url) as ordinary:
        hello_of(ordinary)
        round_trips_ms(ordinary, light, 5)  # warm up
        unloaded = np.median(round_trips_ms(ordinary, light, 25))
        stop, sent = threading.Event(), []
        abusers = [threading.Thread(target=abuse, args=(url, heavy, stop, sent)) for _ in range(2)]
        for thread in abusers:
            thread.start()
        try:
            assert wait_until(lambda: len(sent) >= 2)
            loaded = np.median(round_trips_ms(ordinary, light, 50))
        finally:
            stop.set()
            for thread in abusers:
                thread.join(TIMEOUT)
    print(f"ordinary client median round trip: {unloaded:.2f} ms alone, {loaded:.2f} ms beside two abusers "
          f"({len(sent)} of their frames answered)")  # fmt: skip
    assert loaded < 3.0 * unloaded + 0.5, (unloaded, loaded)


def test_a_client_flooding_costly_pictures_is_told_why_it_is_dropped() -> None:
    limits = ServerLimits(max_fps=1000.0, burst_frames=100, max_pending=3, max_decode_share=0.001)
    heavy = camera_message(0, encode_picture(np.zeros((1000, 1000), np.uint8)))  # ~10 ms to decode
    with running_server(EchoPredictor, limits) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send(heavy)
        assert answers(connection, 1)[0]["type"] == "frame"  # its decoding is now seconds in debt
        send_until_closed(connection, [heavy] * 10)
        replies, closed = replies_until_closed(connection)
    assert replies[-1]["code"] == "too_fast" and "max_decode_share=0.001" in replies[-1]["message"]
    assert not [r for r in replies if r["type"] == "frame"] and closed.rcvd.code == 1008


# --- malformed control messages and headers ---------------------------------------------


def test_deeply_nested_json_is_a_bad_message_not_a_crash(caplog) -> None:
    with pytest.raises(ProtocolError, match="nested too deeply"):
        control_message("[" * 1000)  # short enough to parse, too deep for the parser
    with pytest.raises(ProtocolError, match="at most 1024"):
        control_message("[" * 200_000)
    with caplog.at_level(logging.INFO), running_server(EchoPredictor) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send("[" * 200_000)
        connection.send("[" * 1000)
        connection.send(frame_bytes(3))
        replies = answers(connection, 3)
    assert [(r["type"], r.get("code"), r.get("fatal"), r["seq"]) for r in replies[:2]] == [("error", "bad_message", False, None)] * 2
    assert replies[2]["type"] == "frame" and replies[2]["seq"] == 3
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_two_authorization_headers_are_refused_with_401(caplog) -> None:
    twice = [("Authorization", "Bearer s3cret"), ("Authorization", "Bearer s3cret")]
    with caplog.at_level(logging.INFO), running_server(EchoPredictor, token="s3cret") as (_, url):
        for headers, path in ((twice, ""), (None, "/?token=s3cret&token=s3cret")):
            with pytest.raises(InvalidStatus) as refused, client(url + path, additional_headers=headers):
                pass
            assert refused.value.response.status_code == 401
        with client(url, additional_headers=twice[:1]) as connection:  # one header still works
            hello_of(connection)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_error_answers_carry_seq_and_keep_their_place_in_the_order() -> None:
    bad_picture = camera_message(11, b"nope")
    with running_server(lambda: EchoPredictor(delay_s=0.1)) as (_, url), client(url) as connection:
        hello_of(connection)
        connection.send(frame_bytes(10))  # answered after 0.1 s: the errors must wait for it
        connection.send("not json")
        connection.send(bad_picture)
        connection.send(b"XXXX" + bytes(3000))  # no readable header: no seq
        connection.send(frame_bytes(12))
        replies = answers(connection, 5)
    assert [(r["type"], r["seq"]) for r in replies] == [("frame", 10), ("error", None), ("error", 11), ("error", None), ("frame", 12)]


# --- idle time and the log --------------------------------------------------------------


def test_time_the_server_spends_working_is_not_idle_time() -> None:
    limits = ServerLimits(idle_timeout_s=0.3)
    with running_server(lambda: EchoPredictor(delay_s=0.5), limits) as (server, url), client(url) as connection:
        hello_of(connection)
        for seq in range(2):  # lock-step: the client waits 0.5 s for each answer, sending nothing
            connection.send(frame_bytes(seq))
            assert answers(connection, 1)[0]["seq"] == seq
        for seq in range(2, 5):  # three at once: 1.5 s of queued work
            connection.send(frame_bytes(seq))
        assert [a["seq"] for a in answers(connection, 3)] == [2, 3, 4]
        start = time.monotonic()
        replies, closed = replies_until_closed(connection)  # now it really is idle
        waited = time.monotonic() - start
    assert replies[-1]["code"] == "idle" and closed.rcvd.code == 1008 and 0.25 < waited < 0.5 + 2.0


def test_a_message_over_the_size_limit_is_logged_with_its_close_reason(caplog) -> None:
    small = ServerLimits(max_message_bytes=4096)
    with caplog.at_level(logging.INFO, "vapmodel.serve"), running_server(EchoPredictor, small) as (server, url):
        with client(url) as connection:
            hello_of(connection)
            connection.send(bytes(10_000))
            with pytest.raises(ConnectionClosed):
                answers(connection, 1)
        assert wait_until(lambda: not server.streams)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("1009 (message too big)" in w and "4096 bytes" in w for w in warnings), warnings


def test_quiet_serve_keeps_the_warnings(tmp_path) -> None:
    """`vapmodel serve -q`: no connection notes, but every drop (idle, 1009) as a warning."""
    from helpers import write_tiny_run

    run_dir = write_tiny_run(tmp_path / "run", ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"])
    command = [sys.executable, "-m", "vapmodel.cli", "serve", "--checkpoint", str(run_dir), "--port", "0", "-q",
               "--idle-timeout", "0.3", "--max-message-kb", "4"]  # fmt: skip
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([server.stdout], [], [], 120)  # imports are slow on a loaded CI box
        assert ready, "vapmodel serve printed nothing in 120 s"
        url = server.stdout.readline().split()[3]
        with client(url) as idle:
            hello_of(idle)
            assert replies_until_closed(idle)[0][-1]["code"] == "idle"
        with client(url) as big:
            hello_of(big)
            big.send(bytes(8192))
            replies_until_closed(big)
        time.sleep(0.3)
    finally:
        server.terminate()
        _, err = server.communicate(timeout=TIMEOUT)
    assert "WARNING: closing" in err and "no message for 0.3 s (idle)" in err, err
    assert "1009 (message too big)" in err, err
    assert "connected" not in err and "left after" not in err, err


# --- non-finite audio -------------------------------------------------------------------


def nan_wav(path, rate: int = 16000, seconds: float = 4.0, at_s: float = 2.0, channels: int = 1):
    """A float WAV of quiet noise with 10 NaN samples at ``at_s`` (in the last channel)."""
    samples = 0.05 * np.random.default_rng(0).standard_normal((int(rate * seconds), channels)).astype(np.float32)
    start = int(at_s * rate)
    samples[start : start + 10, -1] = np.nan
    sf.write(path, samples, rate, subtype="FLOAT")
    return path


@pytest.mark.parametrize("rate, channels, channel", [(16000, 1, None), (48000, 1, None), (16000, 2, None), (48000, 2, 1)])
def test_non_finite_samples_in_a_file_are_set_to_zero_with_a_warning(tmp_path, caplog, rate, channels, channel) -> None:
    path = nan_wav(tmp_path / "a.wav", rate, channels=channels)
    reader = AudioReader(path, 16000, block_s=0.5, channel=channel)
    with caplog.at_level(logging.WARNING):
        audio = np.concatenate(list(reader.blocks()))
    assert np.isfinite(audio).all() and len(audio) == 4 * 16000
    repaired = [w for w in reader.stats.warnings if "not finite" in w]
    assert len(repaired) == 1 and f"{path}" in repaired[0] and "10 of" in repaired[0]
    assert "first at 2.000 s; set to 0 (silence)" in repaired[0]
    assert f"{path}" in caplog.text and "not finite (NaN or inf) at 2.000 s" in caplog.text
    assert np.isfinite(reader.stats.rms_dbfs)
    clean = AudioReader(nan_wav(tmp_path / "b.wav", rate, at_s=9.0, channels=channels), 16000, channel=channel)
    list(clean.blocks())
    assert not [w for w in clean.stats.warnings if "not finite" in w]  # no NaN (at 9 s of 4): no warning


def test_repair_nonfinite_counts_and_copies_only_when_needed() -> None:
    clean = np.ones(4, np.float32)
    assert repair_nonfinite(clean)[0] is clean
    fixed, bad = repair_nonfinite(np.array([1.0, np.nan, np.inf, -np.inf], np.float32))
    assert bad == 3 and fixed.tolist() == [1.0, 0.0, 0.0, 0.0] and fixed.dtype == np.float32


def test_the_wire_encoder_refuses_non_finite_audio() -> None:
    audio = SILENCE.copy()
    audio[1, 5] = np.nan
    with pytest.raises(ProtocolError, match="1 non-finite samples"):
        audio_to_pcm16(audio)
    with pytest.raises(ProtocolError, match="non-finite"):
        encode_frame(0, FrameInput(audio))


def test_the_stream_client_sends_a_wav_with_nan_samples_repaired_and_gets_finite_answers(tmp_path, capsys) -> None:
    from vapmodel.predict import read_table

    wav, out = nan_wav(tmp_path / "talk.wav", 16000, seconds=2.4, at_s=1.0, channels=2), tmp_path / "answers.csv"
    with running_server(EchoPredictor, ServerLimits(max_fps=2000.0, burst_frames=100)) as (_, url):
        assert stream_client_main()(["--url", url, "--audio", str(wav), "--out", str(out), "--fast"]) == 0
    err = capsys.readouterr().err
    assert f"stream_client: WARNING: {wav} (channel 1): a sample that is not finite (NaN or inf) at 1.000 s" in err, err
    table = read_table(out)
    assert len(table) == 60 and np.isfinite(table.p_now).all() and np.isfinite(table.va).all()


def test_predict_on_a_wav_with_nan_samples_warns_and_writes_finite_rows(tmp_path, capsys) -> None:
    from helpers import write_tiny_run

    from vapmodel.cli import main
    from vapmodel.predict import read_table

    run_dir = write_tiny_run(tmp_path / "run", ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"])
    wav = nan_wav(tmp_path / "talk.wav", 16000, channels=2)
    out = tmp_path / "pred.csv"
    assert main(["predict", "--checkpoint", str(run_dir), "--audio", str(wav), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"{wav} (channel 1): a sample that is not finite (NaN or inf) at 2.000 s" in err, err
    table = read_table(out)
    assert len(table) == 100 and all(np.isfinite(getattr(table, name)).all() for name in ("p_now", "p_future", "va"))


def test_build_from_a_wav_with_nan_samples_notes_the_repair_and_stores_no_garbage(tmp_path) -> None:
    from trees import layout_c_session

    from vapdata.cli import main
    from vapdata.shards import iter_shard_chunks, session_shards

    root = tmp_path / "root"
    session = layout_c_session(root, "Paris_05", 5)
    samples, rate = sf.read(session / "audio_novice.wav", dtype="float32")
    samples[int(0.5 * rate) : int(0.5 * rate) + 10] = np.nan
    sf.write(session / "audio_novice.wav", samples, rate, subtype="FLOAT")
    out = tmp_path / "out"
    assert main(["build", "noxi", "--root", str(root), "--out", str(out), "--no-progress", "--chunk-s", "1", "--window-s", "1"]) == 0
    (report,) = json.loads((out / "build_report.json").read_text())["sessions"]
    assert any("audio_novice.wav: 10 of" in w and "first at 0.500 s" in w for w in report["warnings"]), report["warnings"]
    audio = np.concatenate([c.audio for c in iter_shard_chunks(session_shards(out, [report["id"]]))], axis=-1)
    audio = audio / 32768.0 if audio.dtype == np.int16 else audio
    assert np.isfinite(audio).all() and np.abs(audio[1, int(0.5 * 16000) - 50 : int(0.5 * 16000) + 60]).max() < 0.4
