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

A picture's width and height are read from its header (PNG IHDR, JPEG frame header)
before anything is decoded: encoded crops must be 112x112, a camera picture may have at
most ``max_picture_pixels`` pixels, and anything else (another format, a header that
cannot be read) is refused, so a small file that claims a huge picture costs nothing.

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
from vapdata.errors import InputError
from vapmodel.frames import FrameInput

MAGIC = b"VAP1"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<4sBBHI")
SIZES = struct.Struct("<II")
AUDIO_BYTES = 2 * SAMPLES_PER_FRAME * 2  # two channels of int16
CROPS_BYTES = 2 * CROP_SIZE * CROP_SIZE
PCM16_SCALE = 32768.0
MAX_PICTURE_PIXELS = 3840 * 2160  # a 4K UHD camera picture; a face needs far less
MAX_CONTROL_CHARS = 1024  # the one control message, {"type": "reset"}, is 17
PNG_SIGNATURE, JPEG_SOI = b"\x89PNG\r\n\x1a\n", b"\xff\xd8"
JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # SOF0-15 (not DHT, JPG, DAC)
JPEG_BARE_MARKERS = frozenset(range(0xD0, 0xD8)) | {0x01}  # RST0-7, TEM: no length field

NO_PICTURES, RAW_CROPS, ENCODED_CROPS, CAMERA_FRAMES = 0, 1, 2, 3
PICTURE_KINDS = {NO_PICTURES: "none", RAW_CROPS: "raw crops", ENCODED_CROPS: "encoded crops",
                 CAMERA_FRAMES: "camera frames"}  # fmt: skip


class ProtocolError(InputError, ValueError):
    """A message that does not follow the wire format; the text says what is wrong.

    ``seq`` is the frame's counter when its header could be read (the error answer echoes it).
    """

    def __init__(self, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.seq = seq


def audio_to_pcm16(audio: np.ndarray) -> bytes:
    """(2, 640) float audio in [-1, 1] -> interleaved stereo PCM16 bytes (rounded, clipped).

    Non-finite samples are refused: PCM16 has no NaN, and casting one gives an arbitrary number.
    """
    audio = np.asarray(audio, np.float32)
    if audio.shape != (2, SAMPLES_PER_FRAME):
        raise ProtocolError(f"audio must be (2, {SAMPLES_PER_FRAME}), got {audio.shape}")
    bad = audio.size - np.count_nonzero(np.isfinite(audio))
    if bad:
        raise ProtocolError(f"audio has {bad} non-finite samples (NaN or inf): set them to 0 first "
                            "(vapdata.media.audio.repair_nonfinite)")  # fmt: skip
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


def picture_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's first frame header, reading no pixels;
    None for anything else (another format, or a header that is cut short or malformed).

    These are the fields the decoders (libpng, libjpeg) size their output by; a JPEG is
    walked marker by marker as libjpeg walks it, and any irregularity is refused rather
    than guessed at.
    """
    if data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR" and len(data) >= 24:
        return struct.unpack_from(">II", data, 16)
    if data[:2] != JPEG_SOI:
        return None
    at = 2
    while at + 4 <= len(data) and data[at] == 0xFF:
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte before a marker
            at += 1
        elif marker in JPEG_BARE_MARKERS:
            at += 2
        elif marker in JPEG_FRAME_MARKERS:
            if at + 9 > len(data):
                return None
            height, width = struct.unpack_from(">HH", data, at + 5)
            return width, height
        elif marker in (0xD9, 0xDA):  # end of image, or scan data before any frame header
            return None
        else:
            at += 2 + int.from_bytes(data[at + 2 : at + 4], "big")
    return None


def check_picture(data: bytes, what: str, max_pixels: int, exact: tuple[int, int] | None = None) -> None:
    """Refuse, from its header alone, a picture that is no JPEG/PNG, is empty, has more than
    ``max_pixels`` pixels, or (``exact``) is not exactly that (width, height)."""
    size = picture_size(data)
    if size is None:
        raise ProtocolError(f"{what}: not a JPEG or PNG picture (no readable header; {len(data)} bytes)")
    width, height = size
    if exact is not None and size != exact:
        raise ProtocolError(f"{what} is {width}x{height}, expected {exact[0]}x{exact[1]}")
    if not 0 < width * height <= max_pixels:
        raise ProtocolError(f"{what} is {width}x{height} = {width * height} pixels; "
                            f"at most {max_pixels} are accepted (the server's max_picture_pixels)")  # fmt: skip


def _decode_gray(data: bytes, what: str) -> np.ndarray:
    """JPEG/PNG bytes whose header :func:`check_picture` passed -> gray (H, W) uint8;
    ProtocolError if it is no 8-bit picture after all.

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


def decode_frame(data: bytes, max_picture_pixels: int = MAX_PICTURE_PIXELS) -> tuple[int, FrameInput]:
    """(seq, frame) of a frame message; every way it can be malformed raises :class:`ProtocolError`
    (with the frame's ``seq`` once the header has been read)."""
    if len(data) < HEADER.size + AUDIO_BYTES:
        raise ProtocolError(f"frame message of {len(data)} bytes; need at least {HEADER.size + AUDIO_BYTES}")
    magic, kind, flags, reserved, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}: expected {MAGIC!r} (protocol version {PROTOCOL_VERSION})")
    try:
        return seq, _frame_body(data, kind, flags, reserved, max_picture_pixels)
    except ProtocolError as error:
        error.seq = seq
        raise


def _frame_body(data: bytes, kind: int, flags: int, reserved: int, max_picture_pixels: int) -> FrameInput:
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
            for picture, key in zip(pictures, "AB"):  # both headers checked before either is decoded
                if picture:
                    check_picture(picture, f"camera {key}", max_picture_pixels)
            message.frames = tuple(_decode_gray(p, f"camera {key}") if p else None for p, key in zip(pictures, "AB"))
    return message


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
    for picture, key in zip(pictures, "AB"):
        if picture:
            check_picture(picture, f"crop {key}", CROP_SIZE * CROP_SIZE, exact=(CROP_SIZE, CROP_SIZE))
    for index, (picture, key) in enumerate(zip(pictures, "AB")):
        if picture:
            faces[index] = _decode_gray(picture, f"crop {key}")  # 112x112 as its header said (EXIF turns keep a square)
    return faces, np.array([bool(p) for p in pictures])


def control_message(text: str) -> dict:
    """A client's JSON control message (``{"type": "reset"}``); ProtocolError otherwise
    (too long, not JSON, nested too deeply for the parser, or unknown)."""
    if len(text) > MAX_CONTROL_CHARS:
        raise ProtocolError(f"text message of {len(text)} characters; a control message has at most "
                            f"{MAX_CONTROL_CHARS}")  # fmt: skip
    try:
        message = json.loads(text)
    except json.JSONDecodeError as error:
        raise ProtocolError(f"text message is not JSON: {error}") from None
    except RecursionError:
        raise ProtocolError("text message is JSON nested too deeply") from None
    if not isinstance(message, dict) or message.get("type") not in ("reset",):
        raise ProtocolError('unknown control message: the only one is {"type": "reset"}')
    return message


def answer_message(seq: int | None, out, face: np.ndarray, latency_ms: float, **extra) -> str:
    """The JSON answer to one frame: the model's outputs for it and the server's latency.

    Camera frames add ``boxes``: per speaker the tracked face square [x0, y0, x1, y1] in
    the picture's pixels, or None; ``extra`` fields (the moments, a room's counters) follow.
    """
    boxes = getattr(out, "boxes", None)
    if boxes is not None:
        extra = {"boxes": [None if np.isnan(b).any() else [round(float(v), 1) for v in b] for b in boxes], **extra}
    return json.dumps({
        "type": "frame", "seq": seq, "frame": int(out.frame),
        "p_now": _floats(out.p_now), "p_future": _floats(out.p_future), "va": _floats(out.va),
        "face": [bool(v) for v in face], "latency_ms": round(latency_ms, 3), **extra,
    })  # fmt: skip


def error_message(code: str, message: str, fatal: bool, seq: int | None = None) -> str:
    """JSON error; ``seq``: the frame it answers (None: no frame, or its header was unreadable);
    ``fatal`` errors are followed by the server closing the connection."""
    return json.dumps({"type": "error", "code": code, "message": message, "fatal": fatal, "seq": seq})


def _floats(values: np.ndarray) -> list[float]:
    """Full float32 precision in JSON (repr of the float64 value)."""
    return [float(v) for v in np.asarray(values, np.float64)]
