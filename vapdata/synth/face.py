"""A frontal, shaded face video per speaker, driven by the conversation.

The face is a drawn oval with hair, darker eye sockets and brows, a lighter nose bridge
and a mouth: the light/dark layout a Haar frontal-face cascade looks for, so the default
detector finds it in (nearly) every frame. Per frame it moves by an affine head pose
(slow drift, a small bob while speaking, a head lift in a turn precursor, a nod before a
backchannel), blinks, and opens the mouth with that speaker's own syllables (and, a few
hundred ms before a taken turn, without sound). Frames are encoded with PyAV as H.264
(yuv420p) in MP4.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np

from vapdata.fsutil import atomic_output
from vapdata.synth.audio import VOWEL_OPENNESS
from vapdata.synth.conversation import Conversation

PRECURSOR_MOUTH = 0.5  # mouth opening of a precursor (an in-breath before speaking)
LIFT_PX = 0.12  # head lift of a precursor, in face heights
PRECURSOR_RISE_S = 0.3  # a precursor is fully shown this soon after it starts
NOD_PX = 0.12  # depth of a nod, in face heights


@dataclass(frozen=True)
class Look:
    """Colours (RGB) of one speaker's face and surroundings."""

    skin: tuple[int, int, int]
    hair: tuple[int, int, int]
    background: tuple[int, int, int]


def draw_look(rng: np.random.Generator) -> Look:
    """A random skin tone, hair colour and wall colour with the contrast the detector needs."""
    base = rng.uniform(0.75, 1.0)
    skin = tuple(int(c * base) for c in (232, 192, 160))
    hair = tuple(int(v) for v in rng.integers(20, 70, size=3))
    background = tuple(int(v) for v in rng.integers(90, 140, size=3))
    return Look(skin, hair, background)


@dataclass(frozen=True)
class FaceTracks:
    """Per-frame controls of the face: all arrays of length ``n_frames``."""

    mouth: np.ndarray  # 0 closed .. 1 wide open
    eyelid: np.ndarray  # 0 open .. 1 closed
    lift: np.ndarray  # 0 .. 1, head raised (precursor)
    nod: np.ndarray  # 0 .. 1, head lowered (nod)
    dx: np.ndarray  # idle drift, in face heights
    dy: np.ndarray
    roll_deg: np.ndarray


def _bump(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """A raised-cosine bump: 0 outside [start, end], 1 at its middle."""
    u = np.clip((t - start) / max(end - start, 1e-6), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * u)


def _precursor_ramp(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """Rises smoothly over 0.3 s from ``start`` (at most until the onset, ``end`` - 0.15 s),
    holds until ``end`` and decays over 0.25 s after it."""
    onset = end - 0.15
    rise = np.clip((t - start) / min(max(onset - start, 1e-6), PRECURSOR_RISE_S), 0.0, 1.0)
    rise = rise * rise * (3 - 2 * rise)
    fall = np.clip(1.0 - (t - end) / 0.25, 0.0, 1.0)
    return np.where(t < end, rise, fall) * (t >= start)


def _blinks(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Eyelid closure: 150 ms blinks at random intervals of 2-6 s."""
    lid = np.zeros_like(t)
    when = rng.uniform(0.5, 3.0)
    while when < t[-1] + 1:
        lid = np.maximum(lid, _bump(t, when, when + 0.15))
        when += rng.uniform(2.0, 6.0)
    return lid


def _drift(t: np.ndarray, rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """Slow idle motion: a sum of three sinusoids with random periods and phases."""
    periods = rng.uniform(3.0, 11.0, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    waves = np.sin(2 * np.pi * t[:, None] / periods[None, :] + phases[None, :])
    return amplitude * waves.sum(axis=1) / 3.0


def face_tracks(
    conv: Conversation, speaker: int, fps: float, rng: np.random.Generator
) -> FaceTracks:
    """The controls of one speaker's face for every video frame of the session."""
    n = int(conv.duration * fps)
    t = np.arange(n) / fps
    mouth = np.zeros(n)
    for utterance in conv.speech_of(speaker):
        for syl in utterance.syllables:
            mouth = np.maximum(mouth, VOWEL_OPENNESS[syl.vowel] * _bump(t, syl.start, syl.end))
    speaking_bob = 0.01 * mouth
    lift, nod = np.zeros(n), np.zeros(n)
    for cue in (c for c in conv.cues if c.speaker == speaker):
        if cue.kind == "precursor":
            lift = np.maximum(lift, _precursor_ramp(t, cue.start, cue.end))
        elif cue.kind == "nod":
            nod = np.maximum(nod, _bump(t, cue.start, cue.end))
    mouth = np.maximum(mouth, PRECURSOR_MOUTH * lift)
    return FaceTracks(
        mouth=mouth,
        eyelid=_blinks(t, rng),
        lift=lift,
        nod=nod,
        dx=_drift(t, rng, 0.03),
        dy=_drift(t, rng, 0.02) + speaking_bob,
        roll_deg=_drift(t, rng, 2.0),
    )


class FaceRenderer:
    """Draws one speaker's face at a given frame size; the static parts are drawn once."""

    def __init__(self, look: Look, width: int, height: int):
        self.look = look
        self.width, self.height = width, height
        self.size = 0.5 * height  # face height unit in pixels
        self.centre = (width / 2.0, height * 0.52)
        self.base = self._static_face()

    def _ellipse(self, img: np.ndarray, dx: float, dy: float, ax: float, ay: float, colour) -> None:
        s, (cx, cy) = self.size, self.centre
        centre = (int(round((cx + dx * s) * 16)), int(round((cy + dy * s) * 16)))
        axes = (max(1, int(round(ax * s * 16))), max(1, int(round(ay * s * 16))))
        cv2.ellipse(img, centre, axes, 0, 0, 360, colour, -1, cv2.LINE_AA, shift=4)

    def _static_face(self) -> np.ndarray:
        skin = np.array(self.look.skin, np.float64)
        img = np.empty((self.height, self.width, 3), np.uint8)
        img[:] = self.look.background
        self._ellipse(img, 0, -0.33, 0.56, 0.5, self.look.hair)
        self._ellipse(img, 0, 0, 0.42, 0.55, self.look.skin)
        for side in (-1, 1):
            self._ellipse(img, side * 0.17, -0.12, 0.11, 0.07, tuple(skin * 0.5))  # socket
            self._ellipse(img, side * 0.17, -0.24, 0.12, 0.025, self.look.hair)  # brow
        self._ellipse(img, 0, 0.0, 0.05, 0.15, tuple(np.minimum(skin * 1.15, 255)))  # bridge
        self._ellipse(img, 0, 0.15, 0.07, 0.025, tuple(skin * 0.7))  # nostrils
        return cv2.GaussianBlur(img, (0, 0), self.size * 0.03)

    def frame(self, tracks: FaceTracks, i: int) -> np.ndarray:
        """Frame ``i`` as an RGB uint8 array."""
        img = self.base.copy()
        skin = np.array(self.look.skin, np.float64)
        for side in (-1, 1):
            open_height = 0.035 * (1.0 - tracks.eyelid[i])
            if open_height > 0.004:
                self._ellipse(img, side * 0.17, -0.12, 0.06, open_height, (35, 30, 30))
        mouth = tracks.mouth[i]
        self._ellipse(img, 0, 0.3, 0.14, 0.03 + 0.04 * mouth, tuple(skin * 0.75))  # lips
        self._ellipse(img, 0, 0.3, 0.11, 0.012 + 0.06 * mouth, (60, 25, 30))  # opening
        return cv2.warpAffine(
            img,
            self._pose(tracks, i),
            (self.width, self.height),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def _pose(self, tracks: FaceTracks, i: int) -> np.ndarray:
        """Affine head pose: roll and drift, lift (up, foreshortened), nod (down)."""
        s, (cx, cy) = self.size, self.centre
        pitch = tracks.nod[i] - tracks.lift[i]
        shift_y = (tracks.dy[i] + NOD_PX * tracks.nod[i] - LIFT_PX * tracks.lift[i]) * s
        squash = 1.0 - 0.06 * abs(pitch)
        rotation = cv2.getRotationMatrix2D((cx, cy), float(tracks.roll_deg[i]), 1.0)
        rotation[1, :2] *= squash
        rotation[1, 2] = cy - rotation[1, 0] * cx - rotation[1, 1] * cy
        rotation[:, 2] += (tracks.dx[i] * s, shift_y)
        return rotation

    def frames(self, tracks: FaceTracks) -> Iterator[np.ndarray]:
        for i in range(len(tracks.mouth)):
            yield self.frame(tracks, i)


def write_video(
    path: Path, frames: Iterator[np.ndarray], fps: int, width: int, height: int
) -> Path:
    """Encode RGB frames as H.264/yuv420p MP4 at ``path`` (atomically, single-threaded)."""
    path = Path(path)
    with atomic_output(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"preset": "veryfast", "crf": "23", "threads": "1"}
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path
