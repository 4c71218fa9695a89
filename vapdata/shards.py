"""Shard format v1: chunk layout, sample encoding/decoding, reproducible tar writing, reading.

The contract is docs/shard-format.md. One sample is one chunk of one session; every
training window (context + future, at a fixed stride) lies inside exactly one chunk, so a
loader reads a chunk and cuts its windows without looking at neighbours. Tars are
byte-reproducible: members sorted, fixed mtime/owner/mode, deterministic encoders (the
H.264 encoder is fed zero-padded frame buffers, see :func:`encode_faces`).
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import platform
import tarfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1
SAMPLE_RATE = 16000
FRAME_HZ = 25
CROP_SIZE = 112
NO_FACE_GREY = 128  # pixel value of the frames stored where no face was found
DEFAULT_SHARD_BYTES = 256 * 1024 * 1024
TAR_MTIME = 0  # fixed member mtime: same inputs -> same tar bytes
TAR_OWNER = "vapdata"
TAR_MODE = 0o444
PARTIAL_SUFFIX = ".partial"  # shards being written; never matched by "*.tar"
SPEAKER_KEYS = ("a", "b")
MEMBERS = (
    "audio.flac",
    "faces_a.mp4",
    "faces_b.mp4",
    "mask.npy",
    "meta.json",
    "va.npy",
    "va_segments.json",
)


class ShardFormatError(ValueError):
    """A sample or shard that does not follow docs/shard-format.md (message says what)."""


# --- chunk and window layout ---------------------------------------------------------


def _exact(value: float) -> Fraction:
    """A decimal number as an exact fraction (0.5 -> 1/2, 0.04 -> 1/25)."""
    return Fraction(str(value))


@dataclass(frozen=True)
class ChunkSpan:
    """One chunk on the session timeline: frames [start_frame, end_frame)."""

    index: int
    start_frame: int
    end_frame: int
    frame_hz: int = FRAME_HZ

    @property
    def n_frames(self) -> int:
        return self.end_frame - self.start_frame

    @property
    def start_s(self) -> float:
        return self.start_frame / self.frame_hz

    @property
    def end_s(self) -> float:
        return self.end_frame / self.frame_hz

    def sample_range(self, sample_rate: int = SAMPLE_RATE) -> tuple[int, int]:
        """Audio sample range of the chunk (exactly ``sample_rate / frame_hz`` per frame)."""
        per_frame = samples_per_frame(sample_rate, self.frame_hz)
        return self.start_frame * per_frame, self.end_frame * per_frame


def samples_per_frame(sample_rate: int = SAMPLE_RATE, frame_hz: int = FRAME_HZ) -> int:
    """Audio samples per video frame; the rates must divide (16 kHz / 25 fps = 640)."""
    if sample_rate % frame_hz:
        raise ValueError(f"sample rate {sample_rate} is not a multiple of frame rate {frame_hz}")
    return sample_rate // frame_hz


@dataclass(frozen=True)
class ChunkLayout:
    """How a session is cut into chunks so that windows are recoverable.

    Window ``j`` starts at ``j * stride_s`` seconds, i.e. at frame
    ``floor(j * stride_s * frame_hz)``, and spans ``window_frames`` frames. Chunk ``k``
    owns windows ``k*M ... k*M + M - 1`` with ``M = (chunk_s - window_s) / stride_s + 1``
    and starts at the first frame of its first window, so each window lies inside exactly
    one chunk (the one that owns it) and chunks start every ``M * stride_s`` seconds.
    """

    chunk_s: float = 60.0
    window_s: float = 12.0
    stride_s: float = 0.5
    frame_hz: int = FRAME_HZ

    def __post_init__(self) -> None:
        chunk, window, stride = _exact(self.chunk_s), _exact(self.window_s), _exact(self.stride_s)
        for name, value in (("chunk_s", chunk), ("window_s", window)):
            if (value * self.frame_hz).denominator != 1:
                raise ValueError(f"{name}={float(value)} is not a whole number of frames")
        if stride * self.frame_hz < 1:
            raise ValueError(f"stride_s={self.stride_s} is shorter than one frame")
        if window <= 0 or chunk < window:
            raise ValueError(f"need 0 < window_s <= chunk_s, got {self.window_s}, {self.chunk_s}")
        if ((chunk - window) / stride).denominator != 1:
            raise ValueError(
                f"chunk_s - window_s = {float(chunk - window)} s is not a multiple of "
                f"stride_s = {self.stride_s} s; choose chunk_s = window_s + k * stride_s"
            )

    @property
    def chunk_frames(self) -> int:
        return int(_exact(self.chunk_s) * self.frame_hz)

    @property
    def window_frames(self) -> int:
        return int(_exact(self.window_s) * self.frame_hz)

    @property
    def windows_per_chunk(self) -> int:
        """M: windows owned by each chunk (97 for 60 s / 12 s / 0.5 s)."""
        return int((_exact(self.chunk_s) - _exact(self.window_s)) / _exact(self.stride_s)) + 1

    @property
    def hop_s(self) -> float:
        """Seconds between chunk starts (48.5 s by default)."""
        return float(self.windows_per_chunk * _exact(self.stride_s))

    def window_start_frame(self, window_index: int) -> int:
        """Session frame where window ``window_index`` starts (floor of its start time)."""
        return math.floor(window_index * _exact(self.stride_s) * self.frame_hz)

    def n_windows(self, n_frames: int) -> int:
        """Number of whole windows in a session of ``n_frames`` frames."""
        if n_frames < self.window_frames:
            return 0
        stride_frames = _exact(self.stride_s) * self.frame_hz
        return math.floor((n_frames - self.window_frames) / stride_frames) + 1

    def chunk_of_window(self, window_index: int) -> int:
        """Index of the chunk that holds window ``window_index``."""
        return window_index // self.windows_per_chunk

    def chunks(self, n_frames: int) -> list[ChunkSpan]:
        """The chunks of a session: they own every window and together cover every frame."""
        if n_frames <= 0:
            return []
        spans: list[ChunkSpan] = []
        n_owning = max(1, math.ceil(self.n_windows(n_frames) / self.windows_per_chunk))
        index = 0
        while index < n_owning or spans[-1].end_frame < n_frames:
            start = self.window_start_frame(index * self.windows_per_chunk)
            end = min(start + self.chunk_frames, n_frames)
            spans.append(ChunkSpan(index, start, end, self.frame_hz))
            index += 1
        return spans

    def windows_in_chunk(self, chunk: ChunkSpan, n_frames: int) -> list[tuple[int, int]]:
        """(window index, first frame inside the chunk) of every window the chunk owns."""
        first = chunk.index * self.windows_per_chunk
        last = min(first + self.windows_per_chunk, self.n_windows(n_frames))
        return [(j, self.window_start_frame(j) - chunk.start_frame) for j in range(first, last)]

    def to_json(self) -> dict:
        return {
            "chunk_s": self.chunk_s,
            "window_s": self.window_s,
            "stride_s": self.stride_s,
            "frame_hz": self.frame_hz,
        }


def chunk_starts(
    duration_s: float,
    chunk_s: float = 60.0,
    window_s: float = 12.0,
    stride_s: float = 0.5,
    frame_hz: int = FRAME_HZ,
) -> list[float]:
    """Start times (seconds, on frame boundaries) of the chunks of a session."""
    layout = ChunkLayout(chunk_s, window_s, stride_s, frame_hz)
    return [c.start_s for c in layout.chunks(math.floor(duration_s * frame_hz + 1e-9))]


# --- one sample ----------------------------------------------------------------------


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


@dataclass
class Chunk:
    """One decoded sample: a chunk of a session with both speakers' streams.

    ``audio`` (2, 640 F) float32 in [-1, 1) or int16; ``faces`` (2, F, 112, 112) uint8;
    ``mask`` (F, 2) bool face present; ``va`` (F, 2) uint8; ``va_segments`` per speaker
    key "a"/"b" in session seconds; ``meta`` the meta.json fields.
    """

    key: str
    audio: np.ndarray
    faces: np.ndarray
    mask: np.ndarray
    va: np.ndarray
    va_segments: dict[str, list[list[float]]]
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.va.shape[0])

    @property
    def start_frame(self) -> int:
        return int(self.meta["start_frame"])

    def validate(self) -> None:
        """Raise ShardFormatError unless all streams have consistent shapes and types."""
        n = self.n_frames
        per_frame = samples_per_frame(self.meta.get("sample_rate", SAMPLE_RATE),
                                      self.meta.get("frame_hz", FRAME_HZ))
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
        if n != self.meta.get("n_frames"):
            raise ShardFormatError(f"{self.key}: meta n_frames {self.meta.get('n_frames')} != {n}")


def sample_key(slug: str, chunk_index: int) -> str:
    """WebDataset key of a chunk: ``<slug>__c<5 digits>``; never contains a dot."""
    if "." in slug:
        raise ValueError(f"session slug {slug!r} contains a dot; WebDataset keys must not")
    return f"{slug}__c{chunk_index:05d}"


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
    """(F, 112, 112) uint8 grey crops -> H.264 in MP4 bytes, byte-deterministic.

    Even single-threaded, x264's AVX-512 code paths made the output differ from run to
    run (measured with libx264 core 165 in PyAV 18); its other SIMD levels are bit-exact
    with its C code, so AVX-512 is left out of the CPU flags x264 may use.
    """
    import av

    buffer = io.BytesIO()
    with av.open(buffer, "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=FRAME_HZ)
        stream.width = stream.height = CROP_SIZE
        stream.pix_fmt = "gray"
        stream.codec_context.thread_count = 1
        stream.options = {
            "crf": str(codec.crf),
            "preset": codec.preset,
            "g": str(codec.gop),
            "threads": "1",
        }
        cpu_flags = x264_cpu_flags()
        if cpu_flags:
            stream.options["x264-params"] = f"asm={cpu_flags}"
        for index, crop in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(crop), format="gray")
            frame.pts = index
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return buffer.getvalue()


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


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _json_bytes(value: object) -> bytes:
    return json.dumps(value, sort_keys=True, ensure_ascii=False, separators=(",", ":")).encode()


def encode_sample(chunk: Chunk, codec: FaceCodec = FaceCodec()) -> dict[str, bytes | str]:
    """Chunk -> WebDataset sample (``__key__`` + member suffix -> bytes)."""
    chunk.validate()
    sample: dict[str, bytes | str] = {
        "__key__": chunk.key,
        "audio.flac": encode_audio(chunk.audio),
        "mask.npy": _npy_bytes(chunk.mask.astype(np.bool_)),
        "va.npy": _npy_bytes(chunk.va.astype(np.uint8)),
        "va_segments.json": _json_bytes(chunk.va_segments),
        "meta.json": _json_bytes(chunk.meta),
    }
    for speaker, faces in zip(SPEAKER_KEYS, chunk.faces):
        sample[f"faces_{speaker}.mp4"] = encode_faces(faces, codec)
    return sample


def decode_sample(sample: dict, audio_dtype: str = "float32") -> Chunk:
    """WebDataset sample (raw bytes per member) -> validated :class:`Chunk`.

    Works on samples from ``webdataset.WebDataset(urls)`` (no decoder) and from
    :func:`iter_shard_samples`. Refuses an unknown ``format_version``.
    """
    key = str(sample.get("__key__", "?"))
    missing = [m for m in MEMBERS if m not in sample]
    if missing:
        raise ShardFormatError(f"sample {key}: missing members {missing}")
    meta = json.loads(sample["meta.json"])
    if meta.get("format_version") != FORMAT_VERSION:
        raise ShardFormatError(
            f"sample {key}: format_version {meta.get('format_version')}, this tool reads "
            f"{FORMAT_VERSION}: rebuild the shards or upgrade vapdata"
        )
    chunk = Chunk(
        key=key,
        audio=decode_audio(sample["audio.flac"], audio_dtype),
        faces=np.stack([decode_faces(sample[f"faces_{s}.mp4"]) for s in SPEAKER_KEYS]),
        mask=np.load(io.BytesIO(sample["mask.npy"]), allow_pickle=False),
        va=np.load(io.BytesIO(sample["va.npy"]), allow_pickle=False),
        va_segments=json.loads(sample["va_segments.json"]),
        meta=meta,
    )
    chunk.validate()
    return chunk


# --- tar shards ----------------------------------------------------------------------


def shard_name(slug: str, number: int) -> str:
    """File name of shard ``number`` of a session."""
    return f"{slug}-{number:06d}.tar"


def session_shard_paths(shards_dir: str | os.PathLike, slug: str) -> list[Path]:
    """Finished shard files of one session in a directory, sorted."""
    return sorted(Path(shards_dir).glob(f"{slug}-[0-9][0-9][0-9][0-9][0-9][0-9].tar"))


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class WrittenShard:
    """A shard written under its temporary name, waiting for :meth:`SessionShardWriter.commit`."""

    name: str
    partial: Path
    sha256: str
    bytes: int
    samples: int


class SessionShardWriter:
    """Writes one session's samples into ``<slug>-NNNNNN.tar`` shards of ~``max_bytes``.

    Shards are written as ``<name>.partial`` and only renamed by :meth:`commit`, after the
    whole session succeeded, so a killed build never leaves a complete-looking shard.
    A new shard starts when the next sample would push the current one past ``max_bytes``.
    """

    def __init__(self, shards_dir: str | os.PathLike, slug: str, max_bytes: int = DEFAULT_SHARD_BYTES):
        self.shards_dir = Path(shards_dir)
        self.slug = slug
        self.max_bytes = int(max_bytes)
        self.written: list[WrittenShard] = []
        self._tar: tarfile.TarFile | None = None
        self._handle = None
        self._size = 0
        self._samples = 0

    def write(self, sample: dict[str, bytes | str]) -> None:
        """Add one encoded sample (members written in sorted order, fixed metadata)."""
        members = sorted((k, v) for k, v in sample.items() if not k.startswith("__"))
        size = sum(_tar_member_bytes(len(v)) for _, v in members)
        if self._tar is not None and self._samples and self._size + size > self.max_bytes:
            self._close_current()
        if self._tar is None:
            self._open_next()
        key = str(sample["__key__"])
        for suffix, value in members:
            data = value.encode() if isinstance(value, str) else bytes(value)
            info = tarfile.TarInfo(f"{key}.{suffix}")
            info.size, info.mtime, info.mode = len(data), TAR_MTIME, TAR_MODE
            info.uname = info.gname = TAR_OWNER
            self._tar.addfile(info, io.BytesIO(data))
        self._size += size
        self._samples += 1

    def close(self) -> list[WrittenShard]:
        """Finish the last shard; returns every shard written (still under temporary names)."""
        if self._tar is not None:
            self._close_current()
        return self.written

    def commit(self) -> list[WrittenShard]:
        """Replace this session's old shards by the new ones (temporary names -> final)."""
        self.close()
        new_names = {w.name for w in self.written}
        for old in session_shard_paths(self.shards_dir, self.slug):
            if old.name not in new_names:
                old.unlink()
        for shard in self.written:
            os.replace(shard.partial, self.shards_dir / shard.name)
        return self.written

    def abort(self) -> None:
        """Remove every temporary file of this writer (after an error in the session)."""
        if self._tar is not None:
            self._tar.close()
            self._handle.close()
            self._tar = None
            Path(self._handle.name).unlink(missing_ok=True)
        for shard in self.written:
            shard.partial.unlink(missing_ok=True)

    def _open_next(self) -> None:
        name = shard_name(self.slug, len(self.written))
        self.shards_dir.mkdir(parents=True, exist_ok=True)
        # held open across write() calls; closed by _close_current() or abort()
        self._handle = open(self.shards_dir / (name + PARTIAL_SUFFIX), "wb")  # noqa: SIM115
        self._tar = tarfile.open(  # noqa: SIM115
            fileobj=self._handle, mode="w", format=tarfile.USTAR_FORMAT
        )
        self._size = 0
        self._samples = 0

    def _close_current(self) -> None:
        self._tar.close()
        self._handle.close()
        partial = Path(self._handle.name)
        name = partial.name[: -len(PARTIAL_SUFFIX)]
        self.written.append(
            WrittenShard(name, partial, file_sha256(partial), partial.stat().st_size, self._samples)
        )
        self._tar = None


def _tar_member_bytes(size: int) -> int:
    """Bytes a member takes in a tar: 512-byte header plus data padded to 512."""
    return 512 + -(-size // 512) * 512


def iter_shard_samples(path: str | os.PathLike) -> Iterator[dict]:
    """Raw samples of one tar shard in order: ``{"__key__", "__url__", suffix: bytes}``.

    Members are grouped by key, the part of the name before the first dot, as WebDataset
    does. Raises ShardFormatError on a truncated or non-tar file.
    """
    current: dict | None = None
    try:
        with tarfile.open(path, mode="r|") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                key, _, suffix = member.name.partition(".")
                if current is not None and current["__key__"] != key:
                    yield current
                    current = None
                if current is None:
                    current = {"__key__": key, "__url__": str(path)}
                current[suffix] = tar.extractfile(member).read()
    except (tarfile.TarError, OSError, EOFError) as error:
        raise ShardFormatError(f"{path}: not a readable tar shard ({error})") from None
    if current is not None:
        yield current


def iter_shard_chunks(paths: Iterable[str | os.PathLike], audio_dtype: str = "float32") -> Iterator[Chunk]:
    """Decoded chunks of several shards, in order."""
    for path in paths:
        for sample in iter_shard_samples(path):
            yield decode_sample(sample, audio_dtype)


def session_shards(shards_dir: str | os.PathLike, session_ids: Sequence[str]) -> list[str]:
    """Paths of the shards of the given sessions, per the index, in index order.

    The training loader selects a split or fold this way: ids from splits.json -> shards.
    Unknown ids raise KeyError naming them.
    """
    from vapdata.index import read_index

    by_id = {entry.id: entry for entry in read_index(shards_dir)}
    unknown = [sid for sid in session_ids if sid not in by_id]
    if unknown:
        raise KeyError(f"sessions not in the index of {shards_dir}: {unknown}")
    return [
        os.fspath(Path(shards_dir) / shard.name)
        for sid in session_ids
        for shard in by_id[sid].shards
    ]
