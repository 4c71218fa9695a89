"""Measure the audio-video offset rule of ``vapdata.align`` on real faces (GRID clips).

    python tools/calibrate_av_offsets.py GRID   (a folder of GRID corpus .mpg clips)
    python tools/calibrate_av_offsets.py GRID --sessions 6 --json offsets.json

Each clip is decoded once with the project's readers (audio: PyAV to a WAV as stored, then
``vapdata.media.audio.load_audio``: mono, 16 kHz; faces: ``crop_video_faces``, Haar,
default crop preset). The clips are split by name into a calibration set and a held-out
set (different talkers). For each set, sessions of 15-30 s are assembled from pieces of
its clips (1.2-3 s sub-segments, consecutive pieces from different talkers, 0.4-1.5 s
silences between them with a still face and microphone noise), in three conditions:
``clean``, ``noise`` (white noise at 30 % of the speech RMS) and ``crosstalk`` (another
assembled session's audio mixed in at 0.3). The audio is then shifted against the video:

- ``sync`` (0) and ``lag`` (4 draws from +-4..+-12 frames): the offset must be found;
- ``far`` (+-30, -40 frames: 1.2-1.6 s, inside the +-2 s search): should be found;
- ``beyond`` (+70, -80 frames, outside the search) and ``mismatch`` (audio of a session
  of the other set): there is no right answer inside the range; must be unreliable.

``dyadic`` sessions (45-90 s) are conversations between two talkers of the set, each
with two of its clips: turns of one to three pieces, an idle face while listening (the
clip's own silent first frames, played back and forth), turns that overlap by up to
0.4 s, and each microphone picking up the other talker at 0.25 (cross-talk). A clip's
material is never repeated within 2.4 s of its earlier use in the same alignment, so no
lag inside the search sees the same syllables twice. For each talker, in sync and at one
in-range lag, the estimate is given that talker's voice activity, as the build does.

The mouth activity and audio energy are computed on the assembled arrays with the build's
functions and fed to ``estimate_av_offset``. An estimate is *right* within 2 frames of
the injected lag. Printed per set: how many estimates of each kind were reliable and
right, and every reliable wrong one. ``--json`` writes the same numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import soundfile as sf

from vapdata.align import audio_energy, estimate_av_offset, mouth_activity
from vapdata.constants import FRAME_HZ, SAMPLES_PER_FRAME
from vapdata.faces.pipeline import crop_video_faces
from vapdata.media.audio import load_audio

RIGHT_WITHIN_FRAMES = 2
SESSION_S = (15.0, 30.0)
PIECE_FRAMES = (30, 75)
GAP_S = (0.4, 1.5)
MIC_NOISE = 0.002  # silence between pieces: -54 dBFS microphone noise
NOISE_OF_SPEECH = 0.3
CROSSTALK_GAIN = 0.3
CONDITIONS = ("clean", "noise", "crosstalk")
IN_RANGE_LAGS = (-12, -10, -8, -6, -4, 4, 6, 8, 10, 12)
FAR_LAGS = (30, -40)
BEYOND_LAGS = (70, -80)
DYADIC_S = (45.0, 90.0)
TURN_PIECES = (1, 3)
PIECE_GAP_FRAMES = (3, 12)  # pauses inside a turn
TURN_GAP_FRAMES = (-10, 20)  # between turns; negative: the turns overlap
IDLE_FRAMES = 10  # a GRID clip's first frames: the talker's face before speaking
REPEAT_GUARD_FRAMES = 60  # a clip's alignment to the timeline differs from its earlier uses by more
DYADIC_CROSSTALK = 0.25


@dataclass
class Clip:
    """One GRID clip on the 25 fps timeline: crops, face flags and 16 kHz mono audio."""

    name: str
    crops: np.ndarray
    present: np.ndarray
    audio: np.ndarray

    @property
    def n_frames(self) -> int:
        return min(len(self.crops), len(self.audio) // SAMPLES_PER_FRAME)


def read_clip(path: Path, scratch: Path) -> Clip:
    """Decode a clip with the project's readers (its audio goes through a WAV as stored)."""
    with av.open(str(path)) as container:
        stream = container.streams.audio[0]
        planes = [frame.to_ndarray() for frame in container.decode(stream)]
        rate = stream.rate
    samples = np.concatenate(planes, axis=1)  # planar: (channels, n)
    if np.issubdtype(samples.dtype, np.integer):
        samples = samples / float(np.iinfo(samples.dtype).max + 1)
    wav = scratch / f"{path.stem}.wav"
    sf.write(wav, samples.T.astype(np.float32), rate)
    audio, _ = load_audio(wav)
    faces = list(crop_video_faces(path))
    return Clip(path.stem, np.stack([f.crop for f in faces]), np.array([f.present for f in faces]), audio)


def assemble(clips: list[Clip], rng: np.random.Generator, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops, face flags and audio of a session of at least ``n_frames`` frames."""
    crops, present, audio, total, last = [], [], [], 0, None
    while total < n_frames:
        choices = [c for c in clips if c is not last] or clips
        clip = choices[rng.integers(len(choices))]
        length = int(rng.integers(PIECE_FRAMES[0], min(PIECE_FRAMES[1], clip.n_frames) + 1))
        start = int(rng.integers(0, clip.n_frames - length + 1))
        gap = int(rng.uniform(*GAP_S) * FRAME_HZ)
        still = clip.crops[start].astype(np.float64) + rng.normal(0, 1.5, (gap, *clip.crops.shape[1:]))
        crops += [np.clip(still, 0, 255).astype(np.uint8), clip.crops[start : start + length]]
        present += [np.ones(gap, bool), clip.present[start : start + length]]
        audio += [rng.normal(0, MIC_NOISE, gap * SAMPLES_PER_FRAME).astype(np.float32),
                  clip.audio[start * SAMPLES_PER_FRAME : (start + length) * SAMPLES_PER_FRAME]]
        total += gap + length
        last = clip
    return np.concatenate(crops), np.concatenate(present), np.concatenate(audio)


def video_late_by(audio: np.ndarray, lag: int, rng: np.random.Generator | None) -> np.ndarray:
    """The audio moved ``lag`` frames earlier, so the video is ``lag`` frames late (negative: early).

    ``audio`` is samples (padded with microphone noise) or, with ``rng`` None, one value
    per frame (a VA track, padded with "not talking").
    """
    per_frame = SAMPLES_PER_FRAME if rng is not None else 1
    if lag >= 0:
        return audio[lag * per_frame :]
    if rng is None:
        return np.concatenate([np.zeros(-lag, audio.dtype), audio])
    pad = rng.normal(0, MIC_NOISE, -lag * per_frame).astype(np.float32)
    return np.concatenate([pad, audio])


def session_audio(audio: np.ndarray, condition: str, other: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if condition == "noise":
        return audio + rng.normal(0, NOISE_OF_SPEECH * audio.std(), len(audio)).astype(np.float32)
    if condition == "crosstalk":
        return audio + CROSSTALK_GAIN * other[: len(audio)]
    return audio


def cases(clips: list[Clip], others: list[Clip], sessions: int, seed: int) -> list[dict]:
    """Every estimate of one set: kind, condition, injected lag (None: no right answer), result."""
    rng = np.random.default_rng(seed)
    out = []
    for index in range(sessions):
        condition = CONDITIONS[index % len(CONDITIONS)]
        n_frames = int(rng.uniform(*SESSION_S) * FRAME_HZ)
        crops, present, audio = assemble(clips, rng, n_frames)
        activity = mouth_activity(crops, present)
        other = assemble(clips, rng, len(audio) // SAMPLES_PER_FRAME + 1)[2]  # covers the audio
        audio = session_audio(audio, condition, other, rng)
        lags = [("sync", 0)] + [("lag", int(k)) for k in rng.choice(IN_RANGE_LAGS, 4, replace=False)]
        lags += [("far", k) for k in FAR_LAGS] + [("beyond", k) for k in BEYOND_LAGS]
        for kind, lag in lags:
            estimate = estimate_av_offset(activity, audio_energy(video_late_by(audio, lag, rng)))
            truth = None if kind == "beyond" else lag
            out.append(record(kind, condition, truth, estimate))
        mismatch = assemble(others, rng, n_frames)[2]
        out.append(record("mismatch", condition, None, estimate_av_offset(activity, audio_energy(mismatch))))
    return out + dyadic_cases(clips, max(1, sessions // 3), rng)


@dataclass
class Talker:
    """One side of an assembled conversation: crops, face flags, own voice and voice activity."""

    crops: np.ndarray
    present: np.ndarray
    voice: np.ndarray
    talking: np.ndarray


def idle_talker(clip: Clip, n_frames: int) -> Talker:
    """A listening talker: the clip's silent first frames back and forth, no voice."""
    order = np.concatenate([np.arange(IDLE_FRAMES), np.arange(IDLE_FRAMES)[::-1]])
    frames = np.resize(order, n_frames)
    return Talker(clip.crops[frames], clip.present[frames], np.zeros(n_frames * SAMPLES_PER_FRAME, np.float32),
                  np.zeros(n_frames, bool))


def conversation(talkers: tuple[list[Clip], list[Clip]], rng: np.random.Generator, n_frames: int) -> list[Talker]:
    """Two talkers taking turns on a timeline of ``n_frames`` (see the module docstring)."""
    sides = [idle_talker(clips[0], n_frames) for clips in talkers]
    alignments: dict[str, list[int]] = {}  # per clip: timeline frame minus clip frame of each use
    t, speaker = 0, int(rng.integers(2))
    while t < n_frames:
        for _ in range(int(rng.integers(TURN_PIECES[0], TURN_PIECES[1] + 1))):
            clip = talkers[speaker][int(rng.integers(len(talkers[speaker])))]
            length = min(int(rng.integers(PIECE_FRAMES[0], min(PIECE_FRAMES[1], clip.n_frames) + 1)), n_frames - t)
            start = int(rng.integers(0, clip.n_frames - length + 1))
            uses = alignments.setdefault(clip.name, [])
            if length <= 0 or any(abs(t - start - u) <= REPEAT_GUARD_FRAMES for u in uses):
                t += PIECE_GAP_FRAMES[0]
                continue
            uses.append(t - start)
            place(sides[speaker], clip, t, start, length)
            t += length + int(rng.integers(*PIECE_GAP_FRAMES))
        speaker = 1 - speaker
        t = max(t + int(rng.integers(*TURN_GAP_FRAMES)), 0)
    return sides


def place(side: Talker, clip: Clip, t: int, start: int, length: int) -> None:
    """Put ``length`` frames of ``clip`` from ``start`` on ``side``'s timeline at frame ``t``."""
    side.crops[t : t + length] = clip.crops[start : start + length]
    side.present[t : t + length] = clip.present[start : start + length]
    spf = SAMPLES_PER_FRAME
    side.voice[t * spf : (t + length) * spf] = clip.audio[start * spf : (start + length) * spf]
    side.talking[t : t + length] = True


def dyadic_cases(clips: list[Clip], sessions: int, rng: np.random.Generator) -> list[dict]:
    """Both talkers of each conversation, in sync and at one in-range lag, given their VA."""
    out = []
    for _ in range(sessions):
        order = rng.permutation(len(clips))
        half = len(clips) // 2
        talkers = ([clips[i] for i in order[:half]], [clips[i] for i in order[half:]])
        sides = conversation(talkers, rng, int(rng.uniform(*DYADIC_S) * FRAME_HZ))
        for own, other in (sides, sides[::-1]):
            microphone = own.voice + DYADIC_CROSSTALK * other.voice
            microphone = microphone + rng.normal(0, MIC_NOISE, len(microphone)).astype(np.float32)
            activity = mouth_activity(own.crops, own.present)
            for lag in (0, int(rng.choice(IN_RANGE_LAGS))):
                audio = video_late_by(microphone, lag, rng)
                talking = video_late_by(own.talking, lag, None)
                estimate = estimate_av_offset(activity, audio_energy(audio), speaking=talking)
                out.append(record("dyadic", "crosstalk", lag, estimate))
    return out


def record(kind: str, condition: str, truth: int | None, estimate) -> dict:
    frames = estimate.offset_s * FRAME_HZ
    right = truth is not None and abs(frames - truth) <= RIGHT_WITHIN_FRAMES
    return {"kind": kind, "condition": condition, "lag_frames": truth, "estimate_frames": round(frames, 2),
            "peak": round(estimate.peak, 3), "reliable": estimate.reliable, "right": right,
            "reason": estimate.reason}


def summary(rows: list[dict]) -> dict:
    """Per kind: estimates, reliable and right, right at all; and the reliable wrong ones."""
    kinds = {}
    for kind in ("sync", "lag", "far", "beyond", "mismatch", "dyadic"):
        sub = [r for r in rows if r["kind"] == kind]
        kinds[kind] = {"n": len(sub), "reliable_right": sum(r["reliable"] and r["right"] for r in sub),
                       "right": sum(r["right"] for r in sub)}
    wrong = [r for r in rows if r["reliable"] and not r["right"]]
    return {"kinds": kinds, "reliable_wrong": wrong}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("grid", type=Path, help="folder with GRID .mpg clips")
    parser.add_argument("--sessions", type=int, default=30, help="sessions per set")
    parser.add_argument("--calibration", default="", help="comma list of clip names (default: first half)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the summary here")
    args = parser.parse_args(argv)
    paths = sorted(args.grid.glob("*.mpg"))
    if len(paths) < 4:
        print(f"{args.grid}: need at least 4 GRID .mpg clips, found {len(paths)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as scratch:
        clips = [read_clip(p, Path(scratch)) for p in paths]
    chosen = set(args.calibration.split(",")) if args.calibration else {c.name for c in clips[: len(clips) // 2]}
    calibration = [c for c in clips if c.name in chosen]
    held_out = [c for c in clips if c.name not in chosen]
    result = {}
    for offset, (label, own, other) in enumerate((("calibration", calibration, held_out),
                                                   ("held_out", held_out, calibration))):
        result[label] = {"clips": [c.name for c in own],
                         **summary(cases(own, other, args.sessions, args.seed + offset))}
        print_set(label, result[label])
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


def print_set(label: str, result: dict) -> None:
    print(f"{label} ({', '.join(result['clips'])}):")
    for kind, counts in result["kinds"].items():
        print(f"  {kind:9s} reliable and right {counts['reliable_right']:3d}/{counts['n']:3d}"
              f"   best lag right {counts['right']:3d}/{counts['n']:3d}")
    print(f"  reliable but wrong: {len(result['reliable_wrong'])}")
    for row in result["reliable_wrong"]:
        print(f"    {row}")


if __name__ == "__main__":
    sys.exit(main())
