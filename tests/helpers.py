"""Helpers shared by several test modules (imported as ``from helpers import ...``).

No test module imports another; what two of them need lives here: fixture VA, fake media
and sessions for the build, test shards of random sessions, a tiny test backbone, the
small training overrides, lossless video writers, streaming and BatchNorm helpers, the
tools/ scripts as modules, and the one-line error check of the CLI.
"""

from __future__ import annotations

import functools
import importlib.util
import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vapdata.annotations.vadtxt import SPEECH, read_vad_txt
from vapdata.build import BuildConfig, build_corpus, build_session
from vapdata.build.config import BuildConfigFile
from vapdata.constants import (
    BUILD_CONFIG_NAME,
    CROP_SIZE,
    NO_FACE_GREY,
    SAMPLE_RATE,
    SAMPLES_PER_FRAME,
    SPEAKER_KEYS,
)
from vapdata.faces.crop import DEFAULT_CROP, crop_description
from vapdata.index import IndexEntry, write_index
from vapdata.media.audio import load_audio
from vapdata.session import Session, Speaker
from vapdata.shards import (
    Chunk,
    ChunkLayout,
    FaceCodec,
    SessionShardWriter,
    encode_sample,
    sample_key,
)
from vapdata.shards.meta import SampleMeta
from vapdata.splits import SplitSession, make_splits, write_splits
from vapdata.synth import synthesize_corpus
from vapdata.va import segments_to_va
from vapmodel.backbones.base import Backbone
from vapmodel.backbones.streaming import StepState, name_state_layers
from vapmodel.config import load_config
from vapmodel.model import build_model
from vapmodel.runs import RunInfo, save_weights, write_run_files

TOOLS = Path(__file__).resolve().parents[1] / "tools"
MS = Fraction(1, 1000)  # presentation-time unit of the test videos
# Small training settings for tests on write_test_shards (seconds per run on a CPU)
OVERRIDES = [
    "data.context_s=2.0", "data.batch_size=2", "data.num_workers=0", "data.shuffle_buffer=8",
    "model.dim=16", "model.heads=2", "model.context_limit_s=0.4", "train.epochs=2",
    "train.max_steps_per_epoch=3", "train.log_every_n_steps=1", "eval.step_s=0.4",
]


def fixture_va(folder: Path, frame_hz: int) -> np.ndarray:
    """VA of a fixture session from its vad_*.txt [speech] rows (duration = last end)."""
    rows = [read_vad_txt(folder / f"vad_{role}.txt") for role in ("expert", "novice")]
    duration = max(row.end for role_rows in rows for row in role_rows)
    segments = [[(r.start, r.end) for r in role_rows if r.label == SPEECH] for role_rows in rows]
    return segments_to_va(segments, duration, frame_hz)


# --- build: fake media and sessions -------------------------------------------------------

FAST = BuildConfig(chunk_s=8.0, window_s=4.0, stride_s=0.5, face_preset="ultrafast")
SEGMENTS = ([(0.5, 2.0), (6.1, 9.3)], [(2.2, 5.9), (10.0, 11.5)])
ABSENT = range(100, 140)  # speaker B has no face on these frames


@dataclass
class FakeVA:
    segments: tuple
    source: str = "fake"
    notes: tuple = ()
    warnings: tuple = ()

    def frames(self, frame_hz, duration_s):
        return segments_to_va(self.segments, duration_s, frame_hz)

    def to_json(self):
        return {k: [list(s) for s in track] for k, track in zip("ab", self.segments)}


@dataclass
class FakeFace:
    crop: np.ndarray
    present: bool
    crop_box: tuple[float, float, float, float] | None = None


def fake_crop_box(source: int) -> tuple[float, float, float, float]:
    """The crop box FakeFaces gives source frame ``source``: moving right 1 px per frame."""
    return (10.0 + source, 20.0, 90.0 + source, 100.0)


class FakeFaces:
    """Face frames whose pixel value is the frame index mod 200; B has a gap."""

    def __init__(self, speaker: int, n_frames: int, shift: int) -> None:
        self.speaker, self.n_frames, self.shift = speaker, n_frames, shift
        self.stats = {"coverage": 1.0 if speaker == 0 else 1 - len(ABSENT) / n_frames}

    def __iter__(self):
        for index in range(self.n_frames):
            source = index + self.shift
            present = not (self.speaker == 1 and index in ABSENT)
            crop = np.full((CROP_SIZE, CROP_SIZE), 20 + source % 200, np.uint8)
            box = fake_crop_box(source) if present else None
            yield FakeFace(crop if present else np.full_like(crop, NO_FACE_GREY), present, box)


class FakeMedia:
    """SessionMedia with known streams: audio sample value encodes its frame index."""

    def __init__(self, duration_a=12.4, duration_b=12.9, video=12.0, fail_at_s=None):
        self.durations_s = {"audio_a": duration_a, "audio_b": duration_b,
                            "video_a": video, "video_b": video}
        self.fail_at_s = fail_at_s

    def durations(self):
        return dict(self.durations_s)

    def va(self, duration_s):
        return FakeVA(SEGMENTS)

    def audio_blocks(self, speaker):
        total = int(self.durations_s[f"audio_{'ab'[speaker]}"] * 16000)

        def blocks():
            for start in range(0, total, 7000):  # blocks not aligned with frames or chunks
                if self.fail_at_s is not None and start > self.fail_at_s * 16000:
                    raise OSError("simulated read error in the middle of the session")
                index = np.arange(start, min(start + 7000, total)) // 640
                yield ((index % 100) / 1000.0 + speaker * 0.5).astype(np.float32)

        return blocks(), lambda: {"silent": False, "clipped_fraction": 0.0}

    def faces(self, speaker, n_frames, shift_s):
        return FakeFaces(speaker, n_frames, int(round(shift_s * 25)))

    def detector_info(self):
        return {"name": "fake"}


def make_session(root: Path, number: int, language: str = "en") -> Session:
    """A Session whose files exist (for fingerprints); the media come from FakeMedia."""
    folder = root / f"s{number:03d}"
    folder.mkdir(parents=True, exist_ok=True)
    speakers = []
    for role in ("expert", "novice"):
        audio = folder / f"{role}.audio.wav"
        audio.write_bytes(b"fake")
        speakers.append(Speaker(role=role, audio=audio))
    return Session(f"fake/{number:03d}", "fake", folder.name, folder, "A", tuple(speakers), language)


MEDIA: dict[str, FakeMedia] = {}  # per-session media overrides of fake_builder (tests set and pop)


def fake_builder(session, out_dir, config, progress):
    return build_session(session, out_dir, config, MEDIA.get(session.id, FakeMedia()), progress=False)


def build(sessions, out, **kwargs):
    return build_corpus(sessions, out, kwargs.pop("config", FAST), progress=False,
                        builder=fake_builder, **kwargs)


# --- shards of random sessions ---------------------------------------------------------

SMALL_LAYOUT = ChunkLayout(chunk_s=8.0, window_s=4.0, stride_s=0.5)


def session_arrays(n_frames: int, seed: int) -> dict[str, np.ndarray]:
    """Random session streams whose values encode the frame index (to check window cutting)."""
    rng = np.random.default_rng(seed)
    frame_ids = np.arange(n_frames)
    audio = np.repeat(frame_ids, SAMPLES_PER_FRAME)[None].repeat(2, 0).astype(np.float32)
    audio[1] *= -1  # speaker B is negative
    faces = np.zeros((2, n_frames, 112, 112), np.uint8)
    faces[0, :, 0, 0] = frame_ids % 256
    faces[1, :, 0, 0] = 255 - frame_ids % 256
    va = (rng.random((n_frames, 2)) < 0.4).astype(np.uint8)
    mask = np.zeros((n_frames, 2), bool)
    mask[:, 0] = True
    return {"audio": audio, "faces": faces, "va": va, "mask": mask}


def boxes_for_mask(mask: np.ndarray) -> np.ndarray:
    """(F, 2, 4) float32 crop boxes for a face mask: a box moving with the frame, NaN without a face."""
    frames = np.arange(len(mask), dtype=np.float32)[:, None, None]
    boxes = np.broadcast_to(np.array([10, 20, 90, 100], np.float32), (len(mask), 2, 4)) + frames
    return np.where(mask[:, :, None], boxes, np.float32(np.nan)).astype(np.float32)


def sample_meta(span, session: str = "synth/s0", language: str | None = "en",
                layout: ChunkLayout = SMALL_LAYOUT, session_n_frames: int | None = None, **fields) -> SampleMeta:
    """A complete meta.json record of chunk ``span`` of a test session (``fields`` override)."""
    session_n_frames = session_n_frames or span.end_frame
    values = {
        "session": session, "corpus": session.split("/")[0], "language": language, "roles": ["a", "b"],
        "frame_hz": 25, "sample_rate": 16000, "session_n_frames": session_n_frames,
        "n_chunks": len(layout.chunks(session_n_frames)), "layout": layout, "va_source": "test", "detector": {"name": "test"},
        "crop": crop_description(DEFAULT_CROP, "test"), "face_lookahead": 0, "face_codec": FaceCodec().to_json(),
        "av_shift_applied": [0.0, 0.0], "tool_version": "test", "chunk_index": span.index,
        "start_frame": span.start_frame, "n_frames": span.n_frames, "start_s": span.start_s, "end_s": span.end_s,
    }
    return SampleMeta(**{**values, **fields})


def chunk_of(arrays: dict[str, np.ndarray], span, session: str = "synth/s0", language: str = "en",
             layout: ChunkLayout = SMALL_LAYOUT, face_lookahead: int = 0) -> Chunk:
    lo, hi = span.start_frame, span.end_frame
    meta = sample_meta(span, session, language, layout, len(arrays["va"]), face_lookahead=face_lookahead)
    return Chunk(
        key=sample_key(session.replace("/", "-"), span.index),
        audio=arrays["audio"][:, lo * SAMPLES_PER_FRAME : hi * SAMPLES_PER_FRAME], faces=arrays["faces"][:, lo:hi],
        mask=arrays["mask"][lo:hi], va=arrays["va"][lo:hi], va_segments={"a": [], "b": []}, meta=meta,
        boxes=boxes_for_mask(arrays["mask"][lo:hi]),
    )


def format1_sample(sample: dict) -> dict:
    """An encoded format-2 sample as a format-1 build wrote it: no ``boxes.npy``; in meta.json
    format_version 1, no crop preset or face look-ahead, bare offsets (``av_offsets_s``)."""
    meta = json.loads(sample["meta.json"])
    for name in ("crop", "face_lookahead"):
        meta.pop(name)
    offsets = meta.pop("av_offsets", None) or [{"offset_s": 0.0}, {"offset_s": 0.0}]
    meta.update(format_version=1, av_offsets_s=[o["offset_s"] for o in offsets])
    old = {k: v for k, v in sample.items() if k != "boxes.npy"}
    old["meta.json"] = json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()
    return old


def format1_index_record(record: dict) -> dict:
    """An index entry's JSON (format 2) as a format-1 build wrote it (no crop, no look-ahead,
    bare offsets)."""
    old = {k: v for k, v in record.items() if k not in ("crop", "face_lookahead", "av_offsets")}
    return {**old, "format_version": 1, "av_offsets_s": [o["offset_s"] for o in record["av_offsets"]]}


def write_test_shards(
    shards_dir: Path, sessions: dict[str, tuple[int, str]], layout: ChunkLayout = SMALL_LAYOUT, seed: int = 0,
    face_lookahead: int = 0,
) -> list[IndexEntry]:
    """Shards + index of random sessions {id: (n_frames, language)}, one shard per session.

    VA is random; audio is noise that is louder while a speaker speaks and each face's
    brightness follows its VA (plus per-frame jitter), so a model can learn from both.
    """
    streams = {}
    for offset, (session, (n_frames, language)) in enumerate(sorted(sessions.items())):
        rng = np.random.default_rng(seed + offset)
        arrays = session_arrays(n_frames, seed + offset)
        loudness = np.repeat(0.05 + 0.4 * arrays["va"].T, SAMPLES_PER_FRAME, axis=1)
        arrays["audio"] = (rng.uniform(-1, 1, loudness.shape) * loudness).astype(np.float32)
        brightness = 60 + 120 * arrays["va"].T + rng.integers(0, 40, arrays["va"].T.shape)
        arrays["faces"] = np.broadcast_to(brightness[..., None, None], (2, n_frames, 112, 112)).astype(np.uint8)
        streams[session] = (arrays, language)
    return write_session_shards(shards_dir, streams, layout, face_lookahead)


def write_session_shards(
    shards_dir: Path, sessions: dict[str, tuple[dict[str, np.ndarray], str]], layout: ChunkLayout = SMALL_LAYOUT,
    face_lookahead: int = 0,
) -> list[IndexEntry]:
    """Shards + index of sessions given as {id: (arrays, language)}, the arrays as :func:`session_arrays`
    makes them (audio (2, 640·F), faces (2, F, 112, 112), va (F, 2), mask (F, 2)); one shard per session."""
    entries = []
    for session, (arrays, language) in sessions.items():
        n_frames = len(arrays["va"])
        slug = session.replace("/", "-")
        writer = SessionShardWriter(shards_dir, slug)
        spans = layout.chunks(n_frames)
        for span in spans:
            writer.write(encode_sample(chunk_of(arrays, span, session, language, layout, face_lookahead)))
        shards = writer.commit()
        segments = {
            key: [[s / 25, e / 25] for s, e in runs(arrays["va"][:, c])] for c, key in enumerate("ab")
        }
        entries.append(IndexEntry(
            id=session, corpus=session.split("/")[0], language=language, duration_s=n_frames / 25,
            n_frames=n_frames, va_source="test", va_segments=segments,
            shards=[{"name": s.name, "sha256": s.sha256, "bytes": s.bytes, "samples": s.samples} for s in shards],
            n_samples=len(spans), chunk_layout=layout, crop=DEFAULT_CROP, face_lookahead=face_lookahead,
        ))
    write_index(shards_dir, entries)
    build = BuildConfig(chunk_s=layout.chunk_s, window_s=layout.window_s, stride_s=layout.stride_s)
    (shards_dir / BUILD_CONFIG_NAME).write_text(json.dumps(BuildConfigFile(build).to_dict()))
    return entries


def write_split_shards(shards_dir: Path, sessions: dict[str, tuple[int, str]], n_folds: int) -> Path:
    """:func:`write_test_shards` plus a seeded splits.json of ``n_folds`` folds."""
    entries = write_test_shards(shards_dir, sessions)
    split_sessions = [SplitSession(e.id, e.language, e.duration_s / 3600) for e in entries]
    write_splits(shards_dir / "splits.json", make_splits(split_sessions, n_folds=n_folds, seed=0))
    return shards_dir


def runs(x: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) frame runs of ones."""
    edges = np.diff(np.concatenate([[0], x.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


# --- a tiny test backbone ------------------------------------------------------------


class FrameConvBackbone(Backbone):
    """Test-only backbone: causal convs on per-frame audio energy and on downsampled faces."""

    dim = 16
    causal = True

    def __init__(self, causal: bool = True) -> None:
        super().__init__()
        self.causal = causal
        self.audio_conv = nn.Conv1d(4, 8, kernel_size=3)
        self.face_conv = nn.Conv1d(16, 8, kernel_size=3)

    def features(self, audio: Tensor, faces: Tensor, state: StepState | None = None) -> dict[str, Tensor]:
        frames = audio.unflatten(-1, (-1, SAMPLES_PER_FRAME))  # (B, T, 640)
        audio_feat = frames.unflatten(-1, (4, -1)).pow(2).mean(-1)  # (B, T, 4)
        small = F.adaptive_avg_pool2d(faces.float() / 255.0, 4).flatten(2)  # (B, T, 16)
        return {"audio": audio_feat, "video": small}

    def encode(self, audio: Tensor, video: Tensor, state: StepState | None = None) -> Tensor:
        pad = (2, 0) if self.causal else (1, 1)
        a = self.audio_conv(F.pad(audio.transpose(1, 2), pad))
        v = self.face_conv(F.pad(video.transpose(1, 2), pad))
        return torch.cat([a, v], dim=1).transpose(1, 2)


def write_tiny_run(
    run_dir: Path, overrides: list[str] = (), build_config: dict | None = None, seed: int = 0
) -> Path:
    """A run directory of the packaged tiny config with random weights (no training needed).

    Enough for everything that only loads a run: streaming, `vapmodel predict`, the server.
    ``build_config`` (e.g. ``{"detector": "haar", "crop": "talknet"}``) is written beside
    it for the live face tracker, as a run trained on built shards would find it.
    """
    torch.manual_seed(seed)
    config = load_config("tiny", list(overrides))
    model = build_model(config)
    write_run_files(run_dir, config, RunInfo(shards=None, causal=model.causal))
    save_weights(model, run_dir / "best.safetensors")
    if build_config is not None:
        record = BuildConfigFile(BuildConfig(**build_config))
        (run_dir / BUILD_CONFIG_NAME).write_text(json.dumps(record.to_dict()))
    return run_dir


def write_synth_recording(folder: Path, minutes: float = 0.1) -> dict[str, Path]:
    """A synthetic two-speaker recording with drawn, Haar-detectable faces.

    Audio as 16 kHz 16-bit WAVs (``audio_a``, ``audio_b``: exact through PCM16, so a
    stream equals a file), the speakers' 320x240 H.264 videos (``video_a``, ``video_b``).
    """
    (session,) = synthesize_corpus(folder / "corpus", sessions=1, minutes=minutes, drop_file=False, progress=False)
    paths = {}
    for key, role in zip(SPEAKER_KEYS, ("expert", "novice")):
        audio, _ = load_audio(session / f"{role}.audio.wav", SAMPLE_RATE)
        paths[f"audio_{key}"] = folder / f"{role}.wav"
        sf.write(paths[f"audio_{key}"], audio, SAMPLE_RATE, subtype="PCM_16")
        paths[f"video_{key}"] = session / f"{role}.video.mp4"
    return paths


# --- videos ------------------------------------------------------------------------------


def write_gray_video(path: Path, frames: list[np.ndarray], times_ms: list[int]) -> Path:
    """Write gray frames losslessly (FFV1 in MKV) at the given presentation times."""
    height, width = frames[0].shape
    with av.open(str(path), "w") as container:
        stream = container.add_stream("ffv1", rate=30)
        stream.width, stream.height, stream.pix_fmt = width, height, "gray"
        stream.time_base = MS
        for array, pts in zip(frames, times_ms, strict=True):
            frame = av.VideoFrame.from_ndarray(array, format="gray")
            frame.pts, frame.time_base = pts, MS
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return path


def expected_sources(times_ms: list[int], n_out: int, fps: int = 25) -> list[int]:
    """Per output i: the latest source frame whose time is before the slot's end (i + 1/2)/fps.

    Outputs before the first frame show what the first occupied output shows.
    """
    shown = [
        max(
            (k for k, t in enumerate(times_ms) if t * MS < Fraction(2 * i + 1, 2 * fps)),
            default=None,
        )
        for i in range(n_out)
    ]
    first = next(k for k in shown if k is not None)
    return [first if k is None else k for k in shown]


def stream_frame_by_frame(backbone: nn.Module, audio: Tensor, faces: Tensor) -> Tensor:
    """``backbone`` fed one video frame (640 samples and one face) per call in one stream:
    the per-frame outputs concatenated along time, to compare with one whole pass."""
    calls = [(audio[:, SAMPLES_PER_FRAME * t : SAMPLES_PER_FRAME * (t + 1)], faces[:, t : t + 1])
             for t in range(faces.shape[1])]
    return torch.cat(stream_calls(backbone, calls), 1)


def stream_calls(module: nn.Module, calls: list[tuple]) -> list:
    """``module(*args, state=...)`` for each ``args`` of ``calls`` in one stream, the explicit
    state of each call passed to the next (the stream starts empty); the outputs."""
    name_state_layers(module)
    state, outputs = {}, []
    with torch.no_grad():
        for args in calls:
            carry = StepState(state)
            outputs.append(module(*args, state=carry))
            state = carry.result()
    return outputs


def in_chunks(module: nn.Module, x: Tensor, sizes: list[int], dim: int = -1, out_dim: int | None = None) -> Tensor:
    """``module`` fed ``x`` chunk by chunk along ``dim`` in one stream (:func:`stream_calls`), the
    outputs concatenated along ``out_dim`` (``dim`` unless given)."""
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    assert sum(sizes) == x.shape[dim]
    outputs = stream_calls(module, [(x.narrow(dim, start, size),) for start, size in zip(starts, sizes)])
    return torch.cat(outputs, dim if out_dim is None else out_dim)


# --- BatchNorm -----------------------------------------------------------------------------


def batchnorms(module: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def randomise_batchnorm_statistics(model: nn.Module, generator: torch.Generator, scale: float) -> None:
    """Running statistics far from the initial ones (so that folding them matters): means
    ``scale`` * N(0, 1), variances U(0.5, 1.5), drawn from ``generator`` module by module."""
    for norm in batchnorms(model):
        norm.running_mean.copy_(torch.randn(norm.running_mean.shape, generator=generator) * scale)
        norm.running_var.copy_(torch.rand(norm.running_var.shape, generator=generator) + 0.5)


# --- tools and the command line --------------------------------------------------------------


@functools.cache
def tool_module(name: str):
    """tools/``name``.py (a script, not a module of the package) as a module, loaded once."""
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """What a refused command wrote to stderr, stripped: one line (a single newline), no traceback."""
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()
