"""Two-device rooms: the jitter buffer's pairing, its bound, late frames, and a room over WebSockets."""

from __future__ import annotations

import json

import numpy as np
import pytest
from live_server import TIMEOUT, EchoPredictor, answers, client, frame_bytes, hello_of, serving
from websockets.exceptions import ConnectionClosed

from vapdata.constants import SAMPLES_PER_FRAME
from vapmodel.frames import FrameInput
from vapmodel.live_page import PageServer
from vapmodel.rooms import JitterBuffer, Pending, joined_frame
from vapmodel.serve import ServerLimits


def item(seq: int, level: float = 0.0) -> Pending:
    return Pending(seq, FrameInput(np.full((2, SAMPLES_PER_FRAME), level, np.float32)), 0.0)


def seqs(steps) -> list[tuple]:
    return [tuple(None if p is None else p.seq for p in pair) for pair in steps]


def test_frames_are_paired_in_arrival_order() -> None:
    buffer = JitterBuffer(depth=3)
    buffer.join(0), buffer.join(1)
    assert buffer.push(0, item(10)) and buffer.ready() == []  # waits for b
    buffer.push(0, item(11))
    buffer.push(1, item(500))
    assert seqs(buffer.ready()) == [(10, 500)]
    buffer.push(1, item(501))
    assert seqs(buffer.ready()) == [(11, 501)]
    assert buffer.late == [0, 0] and buffer.missing == [0, 0]


def test_a_seat_alone_is_stepped_at_once() -> None:
    buffer = JitterBuffer(depth=3)
    buffer.join(0)
    buffer.push(0, item(0))
    assert seqs(buffer.ready()) == [(0, None)] and buffer.missing == [0, 0]  # b is not there: nothing missed


def test_the_wait_is_bounded_and_late_frames_are_dropped_and_counted() -> None:
    buffer = JitterBuffer(depth=3)
    buffer.join(0), buffer.join(1)
    steps = []
    for seq in range(6):  # b's network stalls for 6 frames
        buffer.push(0, item(seq))
        steps += buffer.ready()
    assert seqs(steps) == [(0, None), (1, None), (2, None)]  # each waited 3 frames, then went without b
    assert buffer.missing == [0, 3]
    arrived = [buffer.push(1, item(100 + seq)) for seq in range(6)]  # b's delayed burst
    assert arrived == [False, False, False, True, True, True] and buffer.late == [0, 3]
    assert seqs(buffer.ready()) == [(3, 103), (4, 104), (5, 105)]  # back in step: the same slots paired


def test_what_a_seat_owes_is_bounded_and_forgotten_when_it_leaves() -> None:
    buffer = JitterBuffer(depth=2)
    buffer.join(0), buffer.join(1)
    for seq in range(50):  # b paused for 2 s
        buffer.push(0, item(seq))
        buffer.ready()
    assert buffer.owed[1] == 4  # at most 2 x depth of its frames will be taken as late
    buffer.leave(1)
    assert buffer.owed[1] == 0
    buffer.push(0, item(50))
    assert seqs(buffer.ready()) == [(48, None), (49, None), (50, None)]  # alone now: no more waiting


def test_each_seat_gives_its_own_channel_and_camera() -> None:
    camera = np.full((24, 32), 7, np.uint8)
    a = Pending(0, FrameInput(np.full((2, SAMPLES_PER_FRAME), 0.5, np.float32), frames=(camera, None)), 0.0)
    b = Pending(0, FrameInput(np.full((2, SAMPLES_PER_FRAME), -0.25, np.float32)), 0.0)
    joined = joined_frame((a, b))
    assert joined.audio[0, 0] == 0.5 and joined.audio[1, 0] == -0.25
    assert joined.frames[0] is camera and joined.frames[1] is None
    alone = joined_frame((None, b))
    assert alone.audio[0].max() == 0 and alone.frames is None


@pytest.fixture()
def room_url():
    with serving(PageServer(EchoPredictor, ServerLimits(max_clients=3), workers=2)) as port:
        yield f"ws://127.0.0.1:{port}"


def test_a_room_joins_two_clients_into_one_stream(room_url: str) -> None:
    with client(room_url + "/?room=call&speaker=a") as a, client(room_url + "/?room=call&speaker=b") as b:
        hellos = [json.loads(c.recv(timeout=TIMEOUT)) for c in (a, b)]
        assert [h["room"]["speaker"] for h in hellos] == ["a", "b"] and hellos[0]["room"]["buffer_ms"] == 200
        for seq in range(5):
            a.send(frame_bytes(seq, 0.5))
            b.send(frame_bytes(1000 + seq, 0.25))
        got = [answers(c, 5) for c in (a, b)]
        with client(room_url + "/?room=call&speaker=b") as third:
            refusal = json.loads(third.recv(timeout=TIMEOUT))
    assert refusal["code"] == "seat_taken"
    for answer_a, answer_b in zip(*got):
        assert answer_a["frame"] == answer_b["frame"] and answer_a["p_now"] == answer_b["p_now"]
        assert answer_a["p_now"] == pytest.approx([0.5, 0.25])  # a's channel 0, b's channel 1
        assert answer_b["seq"] == answer_a["seq"] + 1000 and answer_a["room"]["present"] == [True, True]
    assert [x["frame"] for x in got[0]] == list(range(5))


def test_a_bad_room_or_a_full_server_is_refused(room_url: str) -> None:
    with client(room_url + "/?room=no%20spaces&speaker=a") as bad:
        assert json.loads(bad.recv(timeout=TIMEOUT))["code"] == "bad_room"
    with client(room_url + "/?room=r&speaker=c") as bad:
        assert json.loads(bad.recv(timeout=TIMEOUT))["code"] == "bad_room"
    with client(room_url + "/?room=r1&speaker=a") as one, client(room_url + "/?room=r2&speaker=a") as two, \
            client(room_url) as three, client(room_url + "/?room=r3&speaker=a") as four:  # fmt: skip
        for c in (one, two, three):
            assert json.loads(c.recv(timeout=TIMEOUT))["type"] == "hello"
        assert json.loads(four.recv(timeout=TIMEOUT))["code"] == "server_full"


def test_room_seats_count_against_the_client_limit(room_url: str) -> None:
    """Room seats and plain clients share max_clients (3 here): with every slot taken by seats,
    a plain client is refused."""
    with client(room_url + "/?room=r1&speaker=a") as one, client(room_url + "/?room=r1&speaker=b") as two, \
            client(room_url + "/?room=r2&speaker=a") as three:  # fmt: skip
        for c in (one, two, three):
            assert hello_of(c)["room"]["name"] in ("r1", "r2")
        with client(room_url) as plain:
            refusal = json.loads(plain.recv(timeout=TIMEOUT))
            with pytest.raises(ConnectionClosed) as closed:
                plain.recv(timeout=TIMEOUT)
        assert refusal["code"] == "server_full" and closed.value.rcvd.code == 1013


def test_crops_are_refused_in_a_room_and_the_stream_goes_on(room_url: str) -> None:
    faces = np.zeros((2, 112, 112), np.uint8)
    with client(room_url + "/?room=solo&speaker=b") as b:
        b.recv(timeout=TIMEOUT)
        b.send(frame_bytes(7, 0.0, faces=faces))
        b.send(frame_bytes(8, 0.5))
        error, answer = answers(b, 2)
    assert error["code"] == "bad_message" and error["seq"] == 7 and "camera frames" in error["message"]
    assert answer["seq"] == 8 and answer["p_now"] == pytest.approx([0.0, 0.5])  # alone: stepped at once


def test_a_seat_that_keeps_coming_late_is_realigned_not_dropped_for_good() -> None:
    """B starts 8 frames behind A (more than the buffer's 3) and then sends at A's pace: after at
    most 2 x depth late frames its frames are paired again, every one of them."""
    buffer = JitterBuffer(depth=3)
    buffer.join(0), buffer.join(1)
    steps, arrived = [], []
    for seq in range(60):
        buffer.push(0, item(seq))
        steps += buffer.ready()
        if seq >= 8:
            arrived.append(buffer.push(1, item(1000 + seq)))
            steps += buffer.ready()
    assert arrived.count(False) <= 6 and all(arrived[arrived.index(True):])
    paired = [pair for pair in seqs(steps) if None not in pair]
    assert len(paired) >= 40 and seqs(steps)[-1][1] is not None
