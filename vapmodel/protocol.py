"""The wire format of `vapmodel serve`: one binary WebSocket message per 40 ms frame.

A frame message is a 12-byte header, the frame's stereo audio, then optional pictures
(all integers little-endian)::

    offset  size   field
    0       4      magic b"VAP1" (format version 1)
    4       1      pictures: 0 none, 1 raw crops, 2 encoded crops, 3 encoded camera frames
    5       1      faces: bit 0 speaker A has a face, bit 1 speaker B (kind 1 only, else 0)
    6       2      reserved, 0
    8       4      seq: the client's frame counter, echoed in the answer
    12      2560   audio: 640 stereo PCM16 samples at 16 kHz, interleaved A, B
    2572    ...    kind 1: two 112x112 uint8 gray crops (A then B), 25088 bytes
                   kinds 2, 3: uint32 size of A's picture, uint32 size of B's, then the
                   two JPEG or PNG files; size 0 = no face (kind 2) or no camera (kind 3);
                   pictures are read as gray (colour ones are converted)

The server answers every frame with a JSON text message (see :func:`answer_message`);
text messages from the client are JSON control messages (``{"type": "reset"}``).
Everything here is pure encoding and decoding, shared by the server, the client tool
and the tests; no networking.
"""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np

from vapdata.constants import CROP_SIZE, NO_FACE_GREY, SAMPLES_PER_FRAME
from vapmodel.frames import FrameInput

MAGIC = b"VAP1"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<4sBBHI")
SIZES = struct.Struct("<II")
AUDIO_BYTES = 2 * SAMPLES_PER_FRAME * 2  # two channels of int16
CROPS_BYTES = 2 * CROP_SIZE * CROP_SIZE
PCM16_SCALE = 32768.0

NO_PICTURES, RAW_CROPS, ENCODED_CROPS, CAMERA_FRAMES = 0, 1, 2, 3
PICTURE_KINDS = {NO_PICTURES: "none", RAW_CROPS: "raw crops", ENCODED_CROPS: "encoded crops",
                 CAMERA_FRAMES: "camera frames"}  # fmt: skip


class ProtocolError(ValueError):
    """A message that does not follow the wire format; the text says what is wrong."""


def audio_to_pcm16(audio: np.ndarray) -> bytes:
    """(2, 640) float audio in [-1, 1] -> interleaved stereo PCM16 bytes (rounded, clipped)."""
    audio = np.asarray(audio, np.float32)
    if audio.shape != (2, SAMPLES_PER_FRAME):
        raise ProtocolError(f"audio must be (2, {SAMPLES_PER_FRAME}), got {audio.shape}")
    scaled = np.clip(np.round(audio * PCM16_SCALE), -32768, 32767).astype("<i2")
    return scaled.T.tobytes()


def pcm16_to_audio(data: bytes) -> np.ndarray:
    """Interleaved stereo PCM16 bytes -> (2, 640) float32, sample / 32768 (exact for 16-bit input)."""
    samples = np.frombuffer(data, "<i2").reshape(SAMPLES_PER_FRAME, 2)
    return (samples.T.astype(np.float32) / np.float32(PCM16_SCALE)).copy()


def encode_picture(image: np.ndarray, fmt: str = ".png", jpeg_quality: int = 90) -> bytes:
    """A gray or BGR image as PNG (lossless) or JPEG bytes."""
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(fmt, image, params)
    if not ok:
        raise ProtocolError(f"cannot encode a picture of shape {image.shape} as {fmt}")
    return data.tobytes()


def decode_picture(data: bytes, what: str) -> np.ndarray:
    """JPEG/PNG bytes -> gray (H, W) uint8; ProtocolError if it is no 8-bit picture.

    Gray is all the face tracker and the crops use, and a JPEG decodes to gray about
    twice as fast as to colour (no chroma upsampling and conversion).
    """
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None or image.dtype != np.uint8:
        raise ProtocolError(f"{what}: not an 8-bit JPEG or PNG picture ({len(data)} bytes)")
    return image


def encode_frame(seq: int, frame: FrameInput, picture_format: str = ".png", encode_crops: bool = False) -> bytes:
    """One frame message: audio, and the frame's face crops (raw, or encoded as
    ``picture_format`` with ``encode_crops``) or its camera frames (always encoded)."""
    header_audio = audio_to_pcm16(frame.audio)
    faces, mask, frames = frame.faces, frame.mask, frame.frames
    if frames is not None:
        pictures = [b"" if f is None else encode_picture(f, picture_format) for f in frames]
        return _header(CAMERA_FRAMES, 0, seq) + header_audio + SIZES.pack(*map(len, pictures)) + b"".join(pictures)
    if faces is None:
        return _header(NO_PICTURES, 0, seq) + header_audio
    faces = np.asarray(faces, np.uint8)
    if faces.shape != (2, CROP_SIZE, CROP_SIZE):
        raise ProtocolError(f"faces must be (2, {CROP_SIZE}, {CROP_SIZE}) uint8, got {faces.shape}")
    present = np.ones(2, bool) if mask is None else np.asarray(mask, bool)
    if not encode_crops:
        flags = int(present[0]) | int(present[1]) << 1
        return _header(RAW_CROPS, flags, seq) + header_audio + faces.tobytes()
    pictures = [encode_picture(face, picture_format) if on else b"" for face, on in zip(faces, present)]
    return _header(ENCODED_CROPS, 0, seq) + header_audio + SIZES.pack(*map(len, pictures)) + b"".join(pictures)


def _header(kind: int, flags: int, seq: int) -> bytes:
    return HEADER.pack(MAGIC, kind, flags, 0, seq & 0xFFFFFFFF)


def decode_frame(data: bytes) -> tuple[int, FrameInput]:
    """(seq, frame) of a frame message; every way it can be malformed raises :class:`ProtocolError`."""
    if len(data) < HEADER.size + AUDIO_BYTES:
        raise ProtocolError(f"frame message of {len(data)} bytes; need at least {HEADER.size + AUDIO_BYTES}")
    magic, kind, flags, reserved, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}: expected {MAGIC!r} (protocol version {PROTOCOL_VERSION})")
    if kind not in PICTURE_KINDS or reserved or flags > 3 or (flags and kind != RAW_CROPS):
        raise ProtocolError(f"bad header: pictures={kind} faces={flags} reserved={reserved}")
    audio = pcm16_to_audio(data[HEADER.size : HEADER.size + AUDIO_BYTES])
    body = data[HEADER.size + AUDIO_BYTES :]
    message = FrameInput(audio)
    if kind == NO_PICTURES:
        _expect_size(body, 0, "audio-only frame")
    elif kind == RAW_CROPS:
        _expect_size(body, CROPS_BYTES, "raw crops")
        message.faces = np.frombuffer(body, np.uint8).reshape(2, CROP_SIZE, CROP_SIZE).copy()
        message.mask = np.array([flags & 1, flags & 2], bool)
    else:
        pictures = _split_pictures(body)
        if kind == ENCODED_CROPS:
            message.faces, message.mask = _crops_from(pictures)
        else:
            message.frames = tuple(
                decode_picture(p, f"camera {key}") if p else None for p, key in zip(pictures, "AB")
            )
    return seq, message


def _expect_size(body: bytes, size: int, what: str) -> None:
    if len(body) != size:
        raise ProtocolError(f"{what}: {len(body)} bytes after the audio, expected {size}")


def _split_pictures(body: bytes) -> tuple[bytes, bytes]:
    if len(body) < SIZES.size:
        raise ProtocolError("pictures: the two uint32 picture sizes are missing")
    size_a, size_b = SIZES.unpack_from(body)
    pictures = body[SIZES.size :]
    if size_a + size_b != len(pictures):
        raise ProtocolError(f"pictures: sizes {size_a} + {size_b} do not add up to the {len(pictures)} bytes sent")
    return pictures[:size_a], pictures[size_a:]


def _crops_from(pictures: tuple[bytes, bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Decode the two encoded crops; a missing one is the mid-grey no-face crop."""
    faces = np.full((2, CROP_SIZE, CROP_SIZE), NO_FACE_GREY, np.uint8)
    for index, (picture, key) in enumerate(zip(pictures, "AB")):
        if picture:
            crop = decode_picture(picture, f"crop {key}")
            if crop.shape != (CROP_SIZE, CROP_SIZE):
                raise ProtocolError(f"crop {key} is {crop.shape[1]}x{crop.shape[0]}, expected {CROP_SIZE}x{CROP_SIZE}")
            faces[index] = crop
    return faces, np.array([bool(p) for p in pictures])


def control_message(text: str) -> dict:
    """A client's JSON control message (``{"type": "reset"}``); ProtocolError otherwise."""
    try:
        message = json.loads(text)
    except json.JSONDecodeError as error:
        raise ProtocolError(f"text message is not JSON: {error}") from None
    if not isinstance(message, dict) or message.get("type") not in ("reset",):
        raise ProtocolError('unknown control message: the only one is {"type": "reset"}')
    return message


def answer_message(seq: int, out, face: np.ndarray, latency_ms: float) -> str:
    """The JSON answer to one frame: the model's outputs for it and the server's latency."""
    return json.dumps({
        "type": "frame", "seq": seq, "frame": int(out.frame),
        "p_now": _floats(out.p_now), "p_future": _floats(out.p_future), "va": _floats(out.va),
        "face": [bool(v) for v in face], "latency_ms": round(latency_ms, 3),
    })  # fmt: skip


def error_message(code: str, message: str, fatal: bool) -> str:
    """JSON error; ``fatal`` errors are followed by the server closing the connection."""
    return json.dumps({"type": "error", "code": code, "message": message, "fatal": fatal})


def _floats(values: np.ndarray) -> list[float]:
    """Full float32 precision in JSON (repr of the float64 value)."""
    return [float(v) for v in np.asarray(values, np.float64)]
