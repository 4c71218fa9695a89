"""Sample codecs of the shard format: one chunk <-> one WebDataset sample (member -> bytes).

The contract is docs/shard-format.md. Encoders are deterministic so that tars are
byte-reproducible: FLAC for audio, H.264 for face crops (fed zero-padded frame buffers,
see :func:`encode_faces`), ``.npy`` without pickles, compact sorted JSON.
"""

from __future__ import annotations

import functools
import io
import json
import platform
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vapdata.constants import (
    CROP_SIZE,
    FRAME_HZ,
    SAMPLE_RATE,
    SHARD_FORMAT_VERSION,
    SPEAKER_KEYS,
)
from vapdata.errors import InputError
from vapdata.records import RecordError
from vapdata.shards.layout import samples_per_frame
from vapdata.shards.meta import SampleMeta

MEMBERS_V1 = (
    "audio.flac",
    "faces_a.mp4",
    "faces_b.mp4",
    "mask.npy",
    "meta.json",
    "va.npy",
    "va_segments.json",
)
MEMBERS = tuple(sorted((*MEMBERS_V1, "boxes.npy")))


class ShardFormatError(InputError, ValueError):
    """A sample or shard that does not follow docs/shard-format.md (message says what)."""


CORRUPT_SHARD_HINT = "the shard is corrupt: `vapdata verify` lists the damaged sessions, rebuild them with --force"


@dataclass(frozen=True)
class FaceCodec:
    """How face crops are compressed: H.264 (libx264), single-threaded, deterministic."""

    crf: int = 20
    preset: str = "medium"
    gop: int = 250

    def to_json(self) -> dict:
        return {
            "codec": "h264",
            "encoder": "libx264",
            "pix_fmt": "gray",
            "crf": self.crf,
            "preset": self.preset,
            "gop": self.gop,
            "size": CROP_SIZE,
            "fps": FRAME_HZ,
        }


class ChunkFrames:
    """Where a decoded chunk lies in its session: frames from ``va``, start from ``meta``."""

    va: np.ndarray
    meta: SampleMeta

    @property
    def n_frames(self) -> int:
        return int(self.va.shape[0])

    @property
    def start_frame(self) -> int:
        return self.meta.start_frame


@dataclass
class Chunk(ChunkFrames):
    """One decoded sample: a chunk of a session with both speakers' streams.

    ``audio`` (2, 640 F) float32 in [-1, 1) or int16; ``faces`` (2, F, 112, 112) uint8;
    ``mask`` (F, 2) bool face present; ``va`` (F, 2) uint8; ``va_segments`` per speaker
    key "a"/"b" in session seconds; ``meta`` its meta.json record; ``boxes`` (F, 2, 4)
    float32 crop boxes x0, y0, x1, y1 in source-video pixels, NaN where no face (None in a
    format-1 sample, which has none).
    """

    key: str
    audio: np.ndarray
    faces: np.ndarray
    mask: np.ndarray
    va: np.ndarray
    va_segments: dict[str, list[list[float]]]
    meta: SampleMeta
    boxes: np.ndarray | None = None

    def validate(self) -> None:
        """Raise ShardFormatError unless all streams have consistent shapes and types."""
        n = self.n_frames
        per_frame = samples_per_frame(self.meta.sample_rate, self.meta.frame_hz)
        expected = {
            "audio": (2, per_frame * n),
            "faces": (2, n, CROP_SIZE, CROP_SIZE),
            "mask": (n, 2),
            "va": (n, 2),
        }
        for name, shape in expected.items():
            actual = getattr(self, name).shape
            if actual != shape:
                raise ShardFormatError(f"{self.key}: {name} has shape {actual}, expected {shape}")
        if self.mask.dtype != np.bool_ or self.va.dtype != np.uint8 or self.faces.dtype != np.uint8:
            raise ShardFormatError(f"{self.key}: mask/va/faces must be bool/uint8/uint8")
        if n != self.meta.n_frames:
            raise ShardFormatError(f"{self.key}: meta n_frames {self.meta.n_frames} != {n}")
        if self.boxes is not None:
            self._validate_boxes()

    def _validate_boxes(self) -> None:
        """Boxes (F, 2, 4) float32, NaN exactly where the mask says no face."""
        if self.boxes.shape != (self.n_frames, 2, 4) or self.boxes.dtype != np.float32:
            raise ShardFormatError(
                f"{self.key}: boxes must be ({self.n_frames}, 2, 4) float32, "
                f"got {self.boxes.shape} {self.boxes.dtype}"
            )
        missing = np.isnan(self.boxes)
        if (missing.any(axis=2) != ~self.mask).any() or (missing.any(axis=2) != missing.all(axis=2)).any():
            raise ShardFormatError(f"{self.key}: boxes must be NaN exactly where mask is False")


def encode_audio(audio: np.ndarray) -> bytes:
    """(2, S) float (full scale 1.0) or int16 -> 2-channel 16-bit FLAC bytes."""
    import soundfile as sf

    pcm = audio if audio.dtype == np.int16 else float_to_int16(audio)
    buffer = io.BytesIO()
    sf.write(buffer, pcm.T, SAMPLE_RATE, format="FLAC", subtype="PCM_16")
    return buffer.getvalue()


def float_to_int16(audio: np.ndarray) -> np.ndarray:
    """Quantise float audio to int16 the way soundfile reads it back (x * 32768).

    float32 input is scaled in float32, in one temporary array: multiplying by a power of
    two is exact, so the result equals the float64 computation without its four
    float64 temporaries (60 MB for a 60 s stereo chunk).
    """
    audio = np.asarray(audio)
    work_type = np.float32 if audio.dtype == np.float32 else np.float64
    scaled = np.multiply(audio, 32768.0, dtype=work_type)
    np.rint(scaled, out=scaled)
    np.clip(scaled, -32768, 32767, out=scaled)
    return scaled.astype(np.int16)


def decode_audio(data: bytes, dtype: str = "float32") -> np.ndarray:
    """FLAC bytes -> (2, S) array of ``dtype`` ("float32" or "int16")."""
    import soundfile as sf

    samples, _ = sf.read(io.BytesIO(data), dtype=dtype, always_2d=True)
    return np.ascontiguousarray(samples.T)


def encode_faces(frames: np.ndarray, codec: FaceCodec = FaceCodec()) -> bytes:
    """(F, 112, 112) uint8 grey crops -> H.264 in MP4 bytes, byte-deterministic."""
    buffer = io.BytesIO()
    with FaceVideoWriter(buffer, codec) as writer:
        writer.write(frames)
    return buffer.getvalue()


class FaceVideoWriter:
    """Grey crops appended to an H.264 MP4 (a path or a binary buffer) at 25 fps, byte-deterministic.

    Even single-threaded, x264's AVX-512 code paths made the output differ from run to
    run (measured with libx264 core 165 in PyAV 18); its other SIMD levels are bit-exact
    with its C code, so AVX-512 is left out of the CPU flags x264 may use.
    """

    def __init__(self, target: Any, codec: FaceCodec = FaceCodec()) -> None:
        import av

        self.container = av.open(target, "w", format="mp4")
        self.stream = self.container.add_stream("libx264", rate=FRAME_HZ)
        self.stream.width = self.stream.height = CROP_SIZE
        self.stream.pix_fmt = "gray"
        self.stream.codec_context.thread_count = 1
        self.stream.options = {
            "crf": str(codec.crf),
            "preset": codec.preset,
            "g": str(codec.gop),
            "threads": "1",
        }
        cpu_flags = x264_cpu_flags()
        if cpu_flags:
            self.stream.options["x264-params"] = f"asm={cpu_flags}"
        self.frames = 0

    def write(self, crops: np.ndarray) -> None:
        """Append (F, 112, 112) uint8 crops."""
        import av

        for crop in crops:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(crop), format="gray")
            frame.pts = self.frames
            self.container.mux(self.stream.encode(frame))
            self.frames += 1

    def close(self) -> None:
        """Flush the encoder and finish the file."""
        self.container.mux(self.stream.encode(None))
        self.container.close()

    def __enter__(self) -> FaceVideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# numpy's CPU feature names -> x264's, in x264's order; AVX-512 deliberately absent
_X264_CPU_NAMES = (
    ("SSE2", "SSE2"), ("SSE3", "SSE3"), ("SSSE3", "SSSE3"), ("SSE41", "SSE4.1"),
    ("SSE42", "SSE4.2"), ("LZCNT", "LZCNT"), ("AVX", "AVX"), ("FMA3", "FMA3"),
    ("BMI", "BMI1"), ("BMI2", "BMI2"), ("AVX2", "AVX2"),
)


@functools.cache
def x264_cpu_flags() -> str | None:
    """x264 ``asm=`` value: this CPU's SIMD levels without AVX-512 (None off x86-64)."""
    if platform.machine().lower() not in {"x86_64", "amd64"}:
        return None
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__ as features
    return ",".join(x264 for name, x264 in _X264_CPU_NAMES if features.get(name)) or "SSE2"


def decode_faces(data: bytes) -> np.ndarray:
    """MP4 bytes -> (F, 112, 112) uint8 grey frames."""
    import av

    with av.open(io.BytesIO(data)) as container:
        frames = [_luma(f) for f in container.decode(video=0)]
    if not frames:
        return np.zeros((0, CROP_SIZE, CROP_SIZE), np.uint8)
    return np.stack(frames)


def _luma(frame) -> np.ndarray:
    """The stored grey values: the Y plane as is (the H.264 decoder hands gray streams
    out as yuv420p, and a conversion to "gray" would stretch limited to full range)."""
    plane = frame.planes[0]
    rows = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
    return rows[:, : frame.width].copy()


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _json_bytes(value: object) -> bytes:
    return json.dumps(value, sort_keys=True, ensure_ascii=False, separators=(",", ":")).encode()


def encode_sample(chunk: Chunk, codec: FaceCodec = FaceCodec()) -> dict[str, bytes | str]:
    """Chunk -> WebDataset sample (``__key__`` + member suffix -> bytes), format 2."""
    if chunk.boxes is None:
        raise ShardFormatError(f"{chunk.key}: a format-{SHARD_FORMAT_VERSION} sample needs boxes")
    chunk.validate()
    sample: dict[str, bytes | str] = {
        "__key__": chunk.key,
        "audio.flac": encode_audio(chunk.audio),
        "boxes.npy": npy_bytes(chunk.boxes.astype(np.float32)),
        "mask.npy": npy_bytes(chunk.mask.astype(np.bool_)),
        "va.npy": npy_bytes(chunk.va.astype(np.uint8)),
        "va_segments.json": _json_bytes(chunk.va_segments),
        "meta.json": _json_bytes(chunk.meta.to_dict()),
    }
    for speaker, faces in zip(SPEAKER_KEYS, chunk.faces):
        sample[f"faces_{speaker}.mp4"] = encode_faces(faces, codec)
    return sample


def decode_sample(sample: dict, audio_dtype: str = "float32") -> Chunk:
    """WebDataset sample (raw bytes per member) -> validated :class:`Chunk`.

    Works on samples from ``webdataset.WebDataset(urls)`` (no decoder) and from
    :func:`iter_shard_samples`. Reads formats 1 (``boxes`` None) and 2; refuses others.
    """
    key = str(sample.get("__key__", "?"))
    if "meta.json" not in sample:
        raise ShardFormatError(f"sample {key}: missing members ['meta.json']")
    where = f"{sample['__url__']}: {key}" if "__url__" in sample else f"sample {key}"
    meta = decode_meta(sample["meta.json"], where)
    version = meta.format_version
    missing = [m for m in (MEMBERS if version >= 2 else MEMBERS_V1) if m not in sample]
    if missing:
        raise ShardFormatError(f"sample {key}: missing members {missing}")
    chunk = Chunk(
        key=key,
        audio=decoded_member(sample, "audio.flac", lambda data: decode_audio(data, audio_dtype), where),
        faces=np.stack([decoded_member(sample, f"faces_{s}.mp4", decode_faces, where) for s in SPEAKER_KEYS]),
        mask=decoded_member(sample, "mask.npy", npy_array, where),
        va=decoded_member(sample, "va.npy", npy_array, where),
        va_segments=decoded_member(sample, "va_segments.json", json.loads, where),
        meta=meta,
        boxes=decoded_member(sample, "boxes.npy", npy_array, where) if version >= 2 else None,
    )
    try:
        chunk.validate()
    except ShardFormatError as error:
        raise ShardFormatError(f"{sample.get('__url__', 'sample')}: {error}") from None
    return chunk


def decode_meta(data: bytes, where: str, hint: str = CORRUPT_SHARD_HINT) -> SampleMeta:
    """``meta.json`` bytes -> :class:`SampleMeta` (format 1 upgraded); ShardFormatError naming
    ``where`` (shard and sample) when it is not JSON or not a meta.json of a readable format."""
    try:
        meta = decoded_member({"meta.json": data}, "meta.json", json.loads, where, hint)
        return SampleMeta.from_dict(meta, f"{where}.meta.json")
    except RecordError as error:
        raise ShardFormatError(str(error)) from None


def npy_array(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def decoded_member(sample: dict, member: str, decode: Callable[[bytes], Any], where: str,
                   hint: str = CORRUPT_SHARD_HINT) -> Any:  # fmt: skip
    """``decode(sample[member])``; bytes the decoder cannot read raise ShardFormatError
    naming the shard, the sample and the member (not the decoder's bare message) and ``hint``."""
    import av
    import soundfile as sf

    try:
        return decode(sample[member])
    except (av.error.FFmpegError, sf.SoundFileError, ValueError, EOFError) as error:
        raise ShardFormatError(f"{where}.{member}: cannot be decoded ({type(error).__name__}: {error}); {hint}") from None
