"""NoXi and NoXi+J on disk: layouts A (NOVA database), B (MultiMediate) and C (third party).

A tree may mix layouts; each session folder is recognised by its name:

- A ``001_2016-03-17_Paris``: ``<role>.audio.wav``, ``<role>.video.mp4``, SSI streams,
  ``<scheme>.<role>.<annotator>.annotation`` (+ ``~``).
- B ``noxi/<split>/001``, ``noxij/<split>/085``: ``<role>.<feature>.stream~``,
  ``<role>.<name>.annotation.csv`` (transcripts), ``language.annotation.csv``; raw
  media may be absent (features only).
- C ``Paris_01``: ``audio_<role>.wav``, ``vad_<role>.txt``.

Media are found by pattern, not exact name. The same session found in several layouts
is merged into one record (A's files first, then B's, then C's). Languages come from
the metadata sheet or ``language.annotation.csv``, never from the site.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from vapdata.annotations.nova import ANNOTATION_SUFFIX, parse_annotation_filename
from vapdata.corpora.checks import session_problems
from vapdata.corpora.languages import (
    language_from_annotation,
    load_language_tables,
    normalise_language,
)
from vapdata.session import Session, Speaker

ROLES = ("expert", "novice")  # speaker A, speaker B
NOXI_SITES = {"Paris": (1, 25), "Nottingham": (26, 65), "Augsburg": (66, 84)}  # numbering
NOXIJ_RANGE = (85, 150)
RELEASE_SPLITS = {"train", "val", "test", "test-base", "test-additional"}
AUDIO_SUFFIXES = (".wav", ".flac")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")
MAX_DEPTH = 4  # how deep under --root session folders are looked for

_LAYOUT_A = re.compile(r"^(?P<num>\d{3})_(?P<date>[^_]+)_(?P<site>[A-Za-z]+)$")
_LAYOUT_B = re.compile(r"^(?P<num>\d{3})$")
_LAYOUT_C = re.compile(r"^(?P<site>[A-Za-z]+)_(?P<k>\d{1,3})$")
_LAYOUT_ORDER = {"A": 0, "B": 1, "C": 2}


@dataclass(frozen=True)
class _Found:
    """A session folder recognised by name, before its files are read."""

    folder: Path
    layout: str
    corpus: str
    id: str
    site: str | None
    release_split: str | None


def corpus_of_number(number: int) -> str | None:
    """ "noxi" for sessions 1-84, "noxij" for 85-150, None otherwise."""
    if NOXI_SITES["Paris"][0] <= number <= NOXI_SITES["Augsburg"][1]:
        return "noxi"
    if NOXIJ_RANGE[0] <= number <= NOXIJ_RANGE[1]:
        return "noxij"
    return None


def site_of_number(number: int) -> str | None:
    """NoXi recording site of a session number (public numbering), None for NoXi+J."""
    for site, (first, last) in NOXI_SITES.items():
        if first <= number <= last:
            return site
    return None


def discover_noxi(root: str | os.PathLike, corpus: str = "noxi") -> list[Session]:
    """All ``corpus`` ("noxi" or "noxij") sessions under ``root``, sorted by id."""
    root = Path(root)
    found = [f for f in _session_folders(root) if f.corpus == corpus]
    single = len(found) == 1 and found[0].folder == root.resolve()
    languages, table_notes = load_language_tables(root.parent if single else root)
    by_id: dict[str, list[_Found]] = {}
    for item in found:
        by_id.setdefault(item.id, []).append(item)
    sessions = []
    for sid in sorted(by_id):
        copies = sorted(by_id[sid], key=lambda f: (_LAYOUT_ORDER[f.layout], str(f.folder)))
        session = _merge([_read_session(f) for f in copies])
        raw_csv = next((r for f in copies if (r := language_from_annotation(f.folder))), None)
        _set_language(session, languages, raw_csv)
        session.notes.extend(table_notes)
        session.problems = session_problems(session)
        sessions.append(session)
    return sessions


# --- recognising folders -------------------------------------------------------------


def _session_folders(root: Path) -> list[_Found]:
    """Session folders below ``root``; ``root`` itself only when none lie below it.

    A root whose own name looks like a session (``/data/data_1``, ``noxi_2``: layout C's
    ``Site_k``) is a session only if no session folder lies inside it.
    """
    found = _folders_below(root)
    itself = _recognise(root.resolve())
    if not found and itself is not None:  # --root points at one session folder
        return [itself]
    return found


def _folders_below(root: Path) -> list[_Found]:
    found: list[_Found] = []
    for folder, dirs, _ in os.walk(root):
        here = Path(folder)
        depth = len(here.relative_to(root).parts)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        recognised = [item for d in dirs if (item := _recognise(here / d)) is not None]
        found.extend(recognised)
        names = {item.folder.name for item in recognised}
        dirs[:] = [d for d in dirs if d not in names and depth + 1 < MAX_DEPTH]
    return found


def _recognise(folder: Path) -> _Found | None:
    name = folder.name
    if match := _LAYOUT_A.match(name):
        number = int(match["num"])
        corpus = corpus_of_number(number)
        site = match["site"]
        return corpus and _Found(folder, "A", corpus, f"{corpus}/{number:03d}", site, None)
    if (match := _LAYOUT_B.match(name)) and folder.parent.name.lower() in RELEASE_SPLITS:
        number = int(match["num"])
        parent_corpus = folder.parent.parent.name.lower()
        corpus = parent_corpus if parent_corpus in ("noxi", "noxij") else corpus_of_number(number)
        if corpus is None:
            return None
        site = site_of_number(number) if corpus == "noxi" else None
        split = folder.parent.name.lower()
        return _Found(folder, "B", corpus, f"{corpus}/{number:03d}", site, split)
    if match := _LAYOUT_C.match(name):
        site, k = match["site"].capitalize(), int(match["k"])
        if site in NOXI_SITES:
            first, last = NOXI_SITES[site]
            if first + k - 1 <= last:
                return _Found(folder, "C", "noxi", f"noxi/{first + k - 1:03d}", site, None)
            return None
        return _Found(folder, "C", "noxij", f"noxij/{name}", site, None)
    return None


# --- reading one folder --------------------------------------------------------------


def _read_session(found: _Found) -> Session:
    files = sorted(p for p in found.folder.iterdir() if p.is_file())
    speakers = tuple(_read_speaker(role, files, found.layout) for role in ROLES)
    return Session(
        id=found.id,
        corpus=found.corpus,
        original_name=found.folder.name,
        folder=found.folder,
        layout=found.layout,
        speakers=speakers,
        site=found.site,
        release_split=found.release_split,
    )


def _read_speaker(role: str, files: list[Path], layout: str) -> Speaker:
    lower = {p: p.name.lower() for p in files}
    speaker = Speaker(role=role)
    speaker.audio = _pick_media(files, lower, role, "audio", AUDIO_SUFFIXES)
    speaker.video = _pick_media(files, lower, role, "video", VIDEO_SUFFIXES)
    for path in files:
        name = lower[path]
        if name.endswith(ANNOTATION_SUFFIX):
            scheme, file_role, _ = parse_annotation_filename(path)
            if file_role == role:
                speaker.annotations.setdefault(scheme, []).append(path)
        elif name.startswith(f"{role}.") and name.endswith(".annotation.csv"):
            if "transcript" in name:
                speaker.transcript = speaker.transcript or path
            else:
                scheme = name[len(role) + 1 : -len(".annotation.csv")]
                speaker.annotations.setdefault(scheme, []).append(path)
        elif name == f"vad_{role}.txt":
            speaker.vad_txt = path
        elif name.startswith(f"{role}.") and name.endswith(".stream~"):
            speaker.features.append(path)
    return speaker


def _pick_media(
    files: list[Path], lower: dict[Path, str], role: str, kind: str, suffixes: tuple[str, ...]
) -> Path | None:
    """The speaker's audio/video file: ``<role>.<kind>*`` or ``<kind>_<role>*``, plain first."""
    candidates = [
        p
        for p in files
        if p.suffix.lower() in suffixes
        and (lower[p].startswith(f"{role}.{kind}") or lower[p].startswith(f"{kind}_{role}"))
    ]
    # Prefer the plain file ("expert.video.mp4") over variants ("expert.video[crop].mp4").
    candidates.sort(key=lambda p: ("[" in p.name, len(p.name), p.name))
    return candidates[0] if candidates else None


# --- merging, language, problems -----------------------------------------------------


def _merge(copies: list[Session]) -> Session:
    """One record from the same session found in several layouts (first copy wins)."""
    first = copies[0]
    for other in copies[1:]:
        for mine, theirs in zip(first.speakers, other.speakers):
            for attr in ("audio", "video", "transcript", "vad_txt"):
                if getattr(mine, attr) is None:
                    setattr(mine, attr, getattr(theirs, attr))
            for scheme, paths in theirs.annotations.items():
                mine.annotations.setdefault(scheme, []).extend(paths)
            mine.features.extend(p for p in theirs.features if p not in mine.features)
        first.site = first.site or other.site
        first.release_split = first.release_split or other.release_split
        first.notes.append(f"also found as {other.layout} folder {other.folder}")
    if len(copies) > 1:
        first.layout = "+".join(dict.fromkeys(c.layout for c in copies))
    return first


def _set_language(session: Session, table: dict[str, str | None], raw_csv: str | None) -> None:
    """Language from the metadata sheet, else ``language.annotation.csv``; notes if neither."""
    key = f"{session.number:03d}" if session.number is not None else session.original_name
    raw_table = table.get(key)
    raw = raw_table if raw_table is not None else raw_csv
    session.language = normalise_language(raw)
    if raw is None:
        session.notes.append(
            "language unknown: not in the metadata sheet, no language.annotation.csv"
        )
    elif session.language is None:
        session.notes.append(f"language {raw!r} not recognised")
    conflict = raw_table is not None and raw_csv is not None
    if conflict and normalise_language(raw_csv) != session.language:
        session.notes.append(
            f"metadata says {raw_table!r}, language.annotation.csv says {raw_csv!r}: "
            "using the metadata sheet"
        )
