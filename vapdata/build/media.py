"""What a session build reads: the :class:`SessionMedia` protocol (injectable for tests)
and :class:`MediaSources`, which reads it from a session's files."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, Protocol

import numpy as np

from vapdata.build.config import BuildConfig
from vapdata.constants import CROP_SIZE, FRAME_HZ, SAMPLE_RATE, SPEAKER_KEYS
from vapdata.session import Session


class FaceSource(Protocol):
    """Iterable of face frames (``.crop``, ``.present``, ``.crop_box``) with ``.stats`` afterwards."""

    def __iter__(self) -> Iterator[Any]: ...


class SessionMedia(Protocol):
    """The streams of one session; :class:`MediaSources` reads them from the files."""

    def durations(self) -> dict[str, float]: ...

    def va(self, duration_s: float) -> Any: ...

    def audio_blocks(self, speaker: int) -> tuple[Iterator[np.ndarray], Callable[[], dict]]: ...

    def faces(self, speaker: int, n_frames: int, shift_s: float) -> FaceSource | None: ...

    def detector_info(self) -> dict: ...


class MediaSources:
    """Reads a session's audio, video and VA through vapdata.media / faces / va."""

    def __init__(self, session: Session, config: BuildConfig) -> None:
        self.session = session
        self.config = config
        self._video_info: dict[int, Any] = {}

    def durations(self) -> dict[str, float]:
        from vapdata.media.audio import audio_info
        from vapdata.media.video import probe_video

        out = {}
        for index, (key, speaker) in enumerate(zip(SPEAKER_KEYS, self.session.speakers)):
            info = audio_info(speaker.audio)
            out[f"audio_{key}"] = info.frames / info.samplerate
            if speaker.video is not None:
                self._video_info[index] = probe_video(speaker.video)
                out[f"video_{key}"] = self._video_info[index].duration_s
        return out

    def va(self, duration_s: float):
        from vapdata.va import session_va

        return session_va(
            self.session,
            source=self.config.va_source,
            scheme=self.config.va_scheme,
            annotator=self.config.va_annotator,
            duration_s=duration_s,
        )

    def audio_blocks(self, speaker: int):
        from vapdata.media.audio import AudioReader

        reader = AudioReader(self.session.speakers[speaker].audio, SAMPLE_RATE)
        return reader.blocks(), lambda: reader.stats.to_json()

    def faces(self, speaker: int, n_frames: int, shift_s: float):
        """Face crops of one speaker's video on the timeline, the video delayed by ``shift_s``."""
        from vapdata.faces.pipeline import crop_video_faces

        path = self.session.speakers[speaker].video
        if path is None:
            return None
        start = self._video_info[speaker].start_s + shift_s if speaker in self._video_info else None
        return crop_video_faces(
            path, FRAME_HZ, n_frames, self.config.detector, self.config.detector_options or None,
            CROP_SIZE, start_s=start, crop=self.config.crop, lookahead=self.config.face_lookahead,
        )  # fmt: skip

    def detector_info(self) -> dict:
        from vapdata.faces.detectors import make_detector

        return make_detector(self.config.detector, self.config.detector_options or None).describe()
