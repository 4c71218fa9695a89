"""Write synthetic sessions in the on-disk layouts of NoXi (docs/corpora.md, "Accepted layouts").

- A (NOVA database): ``NNN_YYYY-MM-DD_City/<role>.audio.wav``, ``<role>.video.mp4``,
  ``voiceactivity.<role>.synth.annotation`` (+ ``~``), ``transcription.<role>.synth.
  annotation`` (+ ``~``) and ``NoXi_MetaData.xlsx`` (``session_id``, ``Language``).
- B (MultiMediate): ``noxi/<release split>/NNN/`` with ``<role>.audio.wav``,
  ``<role>.video.mp4``, ``<role>.audio.transcript.annotation.csv`` and
  ``language.annotation.csv``.
- C (third-party turn-taking): ``City_NN/audio_<role>.wav`` and ``vad_<role>.txt``.

Sessions are numbered as in NoXi (Paris 001-025, Nottingham 026-065, Augsburg 066-084)
and take the site's usual language, except that the sixth session is Spanish: site is
not language, and the metadata says so.
"""

from __future__ import annotations

import datetime as dt
import io
import itertools
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import openpyxl
import soundfile as sf

from vapdata.annotations.csv import write_nova_csv
from vapdata.annotations.nova import (
    Annotation,
    Label,
    SchemeType,
    annotation_filename,
    write_annotation,
)
from vapdata.annotations.vadtxt import write_vad_txt
from vapdata.fsutil import atomic_output, atomic_write_bytes
from vapdata.synth.conversation import Conversation

LAYOUTS = ("A", "B", "C")
ROLES = ("expert", "novice")
ANNOTATOR = "synth"
VOICE, BREATH = 0, 1
METADATA_FILE = "NoXi_MetaData.xlsx"
# site: (first session number, last session number, first recording day, language)
SITES = {
    "Paris": (1, 25, dt.date(2016, 3, 17), "French"),
    "Nottingham": (26, 65, dt.date(2016, 5, 10), "English"),
    "Augsburg": (66, 84, dt.date(2016, 7, 4), "German"),
}
OTHER_LANGUAGE_INDEX, OTHER_LANGUAGE = 5, "Spanish"
RELEASE_SPLITS = ("train", "train", "val", "test-base")
FIXED_TIME = dt.datetime(2016, 1, 1)  # the date stamped into the metadata workbook


@dataclass(frozen=True)
class SessionPlan:
    """Where and how one synthetic session is written."""

    index: int  # 0-based position in the corpus
    number: int  # NoXi session number (1-84)
    site: str
    date: dt.date
    language: str
    fps: int
    drop: str | None  # the file left out of this session (None: complete)

    @property
    def session_id(self) -> str:
        return f"{self.number:03d}"

    def folder(self, root: Path, layout: str) -> Path:
        """The session folder in ``layout`` under ``root``."""
        if layout == "A":
            return root / f"{self.session_id}_{self.date.isoformat()}_{self.site}"
        if layout == "B":
            return (
                root / "noxi" / RELEASE_SPLITS[self.index % len(RELEASE_SPLITS)] / self.session_id
            )
        return root / f"{self.site}_{self.number - SITES[self.site][0] + 1:02d}"


def session_capacity() -> int:
    """How many sessions the NoXi numbering of the sites has room for (84)."""
    return sum(last - first + 1 for first, last, _, _ in SITES.values())


def plan_sessions(
    n: int, layout: str, fps_30_every: int = 3, drop_file: bool = True
) -> list[SessionPlan]:
    """NoXi-like names, dates, languages and frame rates for ``n`` sessions.

    Every ``fps_30_every``-th session (the 2nd, 5th, ...) is filmed at 30 fps; with
    ``drop_file`` the last session of a corpus of 2 or more misses one file.
    """
    plans, used = [], dict.fromkeys(SITES, 0)
    rotation = itertools.cycle(SITES)
    for i in range(n):
        site = next(s for s in rotation if used[s] < SITES[s][1] - SITES[s][0] + 1)
        first, _, day, language = SITES[site]
        k = used[site]
        used[site] += 1
        plans.append(
            SessionPlan(
                index=i,
                number=first + k,
                site=site,
                date=day + dt.timedelta(days=k),
                language=OTHER_LANGUAGE if i == OTHER_LANGUAGE_INDEX else language,
                fps=30 if i % fps_30_every == 1 else 25,
                drop=_dropped_file(layout) if drop_file and n >= 2 and i == n - 1 else None,
            )
        )
    return plans


def _dropped_file(layout: str) -> str:
    """What goes missing in one session: a video (A), all media (B), a VAD list (C)."""
    return {"A": "novice.video.mp4", "B": "media", "C": "vad_novice.txt"}[layout]


def write_wav(path: Path, samples: np.ndarray, sample_rate: int, subtype: str = "PCM_24") -> Path:
    """Write mono PCM WAV atomically (NoXi: 48 kHz, 24 bit)."""
    with atomic_output(path) as tmp:
        sf.write(tmp, samples, sample_rate, subtype=subtype, format="WAV")
    return path


def voiceactivity_annotation(conv: Conversation, speaker: int) -> Annotation:
    """NOVA ``voiceactivity`` (DISCRETE: VOICE=0, BREATH=1) ground truth of one speaker."""
    rows = [Label(a, b, VOICE, 1.0) for a, b in conv.voice_segments(speaker)]
    rows += [Label(b.start, b.end, BREATH, 1.0) for b in conv.breaths if b.speaker == speaker]
    return Annotation(
        scheme="voiceactivity",
        type=SchemeType.DISCRETE,
        rows=sorted(rows),
        items={VOICE: "VOICE", BREATH: "BREATH"},
        role=ROLES[speaker],
        annotator=ANNOTATOR,
    )


def transcription_annotation(conv: Conversation, speaker: int) -> Annotation:
    """NOVA ``transcription`` (FREE) of one speaker: one row per IPU or backchannel."""
    rows = [Label(u.start, u.end, u.text, 1.0) for u in conv.speech_of(speaker)]
    return Annotation(
        scheme="transcription", type=SchemeType.FREE, rows=rows,
        role=ROLES[speaker], annotator=ANNOTATOR,
    )  # fmt: skip


def write_annotations_a(folder: Path, conv: Conversation) -> list[Path]:
    """The NOVA ground-truth annotations of both speakers (layout A)."""
    paths = []
    for speaker, role in enumerate(ROLES):
        for annotation in (
            voiceactivity_annotation(conv, speaker),
            transcription_annotation(conv, speaker),
        ):
            name = annotation_filename(annotation.scheme, role, ANNOTATOR)
            paths.append(write_annotation(folder / name, annotation))
    return paths


def write_annotations_b(folder: Path, conv: Conversation, language: str) -> list[Path]:
    """MultiMediate transcripts and the language label (layout B)."""
    paths = [
        write_nova_csv(
            folder / f"{role}.audio.transcript.annotation.csv", transcription_annotation(conv, s)
        )
        for s, role in enumerate(ROLES)
    ]
    language_row = Annotation(
        "language", SchemeType.FREE, rows=[Label(0.0, conv.duration, language, 1.0)]
    )
    paths.append(write_nova_csv(folder / "language.annotation.csv", language_row))
    return paths


def write_vad_lists_c(folder: Path, conv: Conversation, plan: SessionPlan) -> list[Path]:
    """``vad_<role>.txt`` speech/silence lists (layout C), minus a dropped one."""
    paths = []
    for speaker, role in enumerate(ROLES):
        name = f"vad_{role}.txt"
        if plan.drop == name:
            continue
        paths.append(
            write_vad_txt(
                folder / name, conv.voice_segments(speaker), f"audio_{role}", conv.duration
            )
        )
    return paths


def media_names(layout: str) -> tuple[str, str | None]:
    """File-name patterns of audio and video for a layout (``{role}`` to fill in)."""
    if layout == "C":
        return "audio_{role}.wav", None
    return "{role}.audio.wav", "{role}.video.mp4"


def write_metadata(root: Path, plans: list[SessionPlan]) -> Path:
    """``NoXi_MetaData.xlsx`` with one row per session (``session_id``, ``Language``).

    Byte-reproducible: the workbook's dates and the zip members' times are fixed.
    """
    workbook = openpyxl.Workbook()
    sheet = workbook.active
    sheet.title = "sessions"
    sheet.append(["session_id", "Language", "Site", "Date"])
    for p in plans:
        sheet.append([p.session_id, p.language, p.site, p.date.isoformat()])
    workbook.properties.created = workbook.properties.modified = FIXED_TIME
    buffer = io.BytesIO()
    workbook.save(buffer)
    atomic_write_bytes(root / METADATA_FILE, _with_fixed_zip_times(buffer.getvalue()))
    return root / METADATA_FILE


def _with_fixed_zip_times(data: bytes) -> bytes:
    """The same zip archive with every member, and the workbook's save time, at FIXED_TIME."""
    stamp = FIXED_TIME.strftime("%Y-%m-%dT%H:%M:%SZ").encode()
    out = io.BytesIO()
    with (
        zipfile.ZipFile(io.BytesIO(data)) as src,
        zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst,
    ):
        for info in src.infolist():
            member = zipfile.ZipInfo(info.filename, date_time=FIXED_TIME.timetuple()[:6])
            member.compress_type = zipfile.ZIP_DEFLATED
            content = src.read(info)
            if info.filename == "docProps/core.xml":  # openpyxl stamps the save time here
                content = re.sub(rb"(<dcterms:modified[^>]*>)[^<]*", rb"\g<1>" + stamp, content)
            dst.writestr(member, content)
    return out.getvalue()
