"""User manifests: the way in for EDR and any other dyadic corpus (see docs/corpora.md).

A manifest maps each session to its two speakers' files. CSV (one row per speaker)::

    session,speaker,role,audio,video,va,transcript,language
    haru_03,A,user,haru_03/user.wav,haru_03/user.mp4,haru_03/vad_user.txt,,ja
    haru_03,B,robot,haru_03/robot.wav,,,,ja

or JSON/YAML::

    corpus: edr
    sessions:
      - id: haru_03
        language: ja
        speakers:
          - {role: user, audio: haru_03/user.wav, video: haru_03/user.mp4, va: ...}
          - {role: robot, audio: haru_03/robot.wav}

``speaker`` (A/B or 0/1) orders the two rows; without it, file order is used. Relative
paths are taken from ``root`` (default: the manifest's folder). ``va`` may be a
``vad_*.txt`` list, a NOVA ``.annotation`` or a ``start;end;label;conf`` CSV.

Ids must be unique, and so must the shard names they become (:attr:`Session.slug`:
``x/1`` and ``x-1`` would share one): either clash is a ManifestError naming both rows.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from vapdata.annotations.nova import ANNOTATION_SUFFIX, parse_annotation_filename
from vapdata.corpora.checks import session_problems
from vapdata.corpora.languages import normalise_language
from vapdata.errors import InputError
from vapdata.fsutil import read_text
from vapdata.session import Session, Speaker

MANIFEST_NAMES = ("manifest.csv", "manifest.yaml", "manifest.yml", "manifest.json")
MANIFEST_VA_SCHEME = "va"  # annotations key for a manifest's CSV VA file
_SPEAKER_ORDER = {"a": 0, "0": 0, "b": 1, "1": 1}


class ManifestError(InputError, ValueError):
    """A manifest that cannot be used; the message names the file, row and fix."""


def find_manifest(root: str | os.PathLike) -> Path | None:
    """A ``manifest.{csv,yaml,yml,json}`` directly in ``root``, if there is one."""
    for name in MANIFEST_NAMES:
        if (Path(root) / name).is_file():
            return Path(root) / name
    return None


@dataclass
class _Record:
    """The speaker rows of one manifest session and where each is in the file."""

    rows: list[dict] = field(default_factory=list)
    where: list[str] = field(default_factory=list)  # "line 3" (CSV) or "session #2 (line 9)"


def read_manifest(
    path: str | os.PathLike, corpus: str = "dyadic", root: str | os.PathLike | None = None
) -> list[Session]:
    """Sessions listed in a manifest, sorted by id; missing files are noted, not fatal."""
    path = Path(path)
    base = Path(root) if root is not None else path.parent
    records = _csv_records(path) if path.suffix.lower() == ".csv" else _structured_records(path)
    sessions = [_session(sid, record, corpus, base, path) for sid, record in records.items()]
    _check_unique_slugs(sessions, records, path)
    return sorted(sessions, key=lambda s: s.id)


def _csv_records(path: Path) -> dict[str, _Record]:
    reader = csv.DictReader(read_text(path).splitlines())
    fields = {f.strip().lower() for f in reader.fieldnames or []}
    if not {"session", "audio"} <= fields:
        raise ManifestError(f"{path}: a CSV manifest needs at least 'session' and 'audio' columns")
    records: dict[str, _Record] = {}
    for row in reader:
        row = {k.strip().lower(): (v or "").strip() for k, v in row.items() if k}
        if not row["session"]:
            raise ManifestError(f"{path}: line {reader.line_num} has no session id")
        record = records.setdefault(row["session"], _Record())
        record.rows.append(row)
        record.where.append(f"line {reader.line_num}")
    return records


def _structured_records(path: Path) -> dict[str, _Record]:
    data, lines = _load_structured(path)
    records: dict[str, _Record] = {}
    for number, entry in enumerate(data["sessions"], start=1):
        where = f"session #{number}" + (f" (line {lines[number - 1]})" if lines else "")
        speakers = entry.get("speakers") if isinstance(entry, dict) else None
        if "id" not in (entry or {}) or not isinstance(speakers, list):
            raise ManifestError(f"{path}: {where} needs 'id' and a 'speakers' list")
        if not all(isinstance(spk, dict) for spk in speakers):
            raise ManifestError(
                f"{path}: {where}: each speaker must be a mapping (role, audio, ...)"
            )
        sid = "" if entry["id"] is None else str(entry["id"]).strip()
        if not sid:
            raise ManifestError(f"{path}: {where} has an empty id")
        if sid in records:
            raise ManifestError(
                f"{path}: {records[sid].where[0]} and {where} both have id {sid!r}; "
                "ids must be unique"
            )
        rows = [
            {
                **{k: str(v) for k, v in spk.items() if v is not None},
                "language": entry.get("language", ""),
            }
            for spk in speakers
        ]
        records[sid] = _Record(rows, [where] * len(rows))
    return records


def _load_structured(path: Path) -> tuple[dict, list[int] | None]:
    """The parsed JSON/YAML manifest, and for YAML the line of each ``sessions`` entry."""
    text = read_text(path)
    is_json = path.suffix.lower() == ".json"
    try:
        data = json.loads(text) if is_json else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as error:
        raise ManifestError(f"{path}: not valid {'JSON' if is_json else 'YAML'}: {error}") from None
    if not isinstance(data, dict) or not isinstance(data.get("sessions"), list):
        raise ManifestError(f"{path}: expected a mapping with a 'sessions' list")
    return data, None if is_json else _yaml_entry_lines(text)


def _yaml_entry_lines(text: str) -> list[int]:
    """1-based line of each item of the top-level ``sessions`` list of a YAML document."""
    root = yaml.compose(text)
    for key, value in root.value:
        if key.value == "sessions":
            return [item.start_mark.line + 1 for item in value.value]
    return []


def _check_unique_slugs(sessions: list[Session], records: dict[str, _Record], path: Path) -> None:
    """Two ids that become one shard name (``x/1``, ``x-1``) would overwrite each other."""
    seen: dict[str, Session] = {}
    for session in sessions:
        other = seen.setdefault(session.slug, session)
        if other is not session:
            first, second = (records[s.original_name].where[0] for s in (other, session))
            raise ManifestError(
                f"{path}: ids {other.original_name!r} ({first}) and {session.original_name!r} "
                f"({second}) both become the shard name {session.slug!r}; rename one"
            )


def _session(sid: str, record: _Record, corpus: str, base: Path, path: Path) -> Session:
    rows = record.rows
    if len(rows) != 2:
        raise ManifestError(
            f"{path}: session {sid!r} has {len(rows)} speaker rows ({', '.join(record.where)}); "
            "a dyadic session needs exactly 2 (a duplicate id?)"
        )
    if all(r.get("speaker") for r in rows):
        order = [_SPEAKER_ORDER.get(r["speaker"].strip().lower()) for r in rows]
        if sorted(o for o in order if o is not None) != [0, 1]:
            raise ManifestError(
                f"{path}: session {sid!r} ({', '.join(record.where)}): 'speaker' must be "
                "A and B (or 0 and 1)"
            )
        rows = [r for _, r in sorted(zip(order, rows), key=lambda pair: pair[0])]
    notes: list[str] = []
    speakers = tuple(_speaker(row, index, base, notes) for index, row in enumerate(rows))
    raw_language = next((r["language"] for r in rows if r.get("language")), None)
    session = Session(
        id=f"{corpus}/{sid}",
        corpus=corpus,
        original_name=sid,
        folder=None,
        layout="manifest",
        speakers=speakers,
        language=normalise_language(raw_language),
        notes=notes,
    )
    if raw_language is None:
        notes.append("language unknown: the manifest gives none")
    elif session.language is None:
        notes.append(f"language {raw_language!r} not recognised")
    session.problems = session_problems(session)
    return session


def _speaker(row: dict, index: int, base: Path, notes: list[str]) -> Speaker:
    role = row.get("role") or "AB"[index]
    speaker = Speaker(role=role)
    speaker.audio = _existing(row.get("audio"), base, f"{role} audio", notes)
    speaker.video = _existing(row.get("video"), base, f"{role} video", notes)
    speaker.transcript = _existing(row.get("transcript"), base, f"{role} transcript", notes)
    va = _existing(row.get("va"), base, f"{role} VA", notes)
    if va is not None:
        if va.name.endswith(ANNOTATION_SUFFIX):
            scheme, _, _ = parse_annotation_filename(va)
            speaker.annotations[scheme] = [va]
        elif va.suffix.lower() == ".txt":
            speaker.vad_txt = va
        else:
            speaker.annotations[MANIFEST_VA_SCHEME] = [va]
    return speaker


def _existing(value: str | None, base: Path, what: str, notes: list[str]) -> Path | None:
    if not value:
        return None
    path = Path(value).expanduser()
    path = path if path.is_absolute() else base / path
    if not path.is_file():
        notes.append(f"{what} listed but not found: {path}")
        return None
    return path
