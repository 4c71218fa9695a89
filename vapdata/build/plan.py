"""Planning a corpus build: this ``--part``'s sessions, which are up to date, which cannot
be built, and the leftovers of a killed build to clear."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from vapdata.build.config import BuildConfig, input_fingerprint
from vapdata.constants import BUILD_REPORT_NAME, INDEX_NAME
from vapdata.index import IndexEntry, check_part, part_tag, partial_index_name, read_index_file
from vapdata.session import Session
from vapdata.shards import PARTIAL_SUFFIX


@dataclass
class BuildPlan:
    """Which sessions a build will build, skip, or cannot build."""

    to_build: list[Session]
    skipped: list[dict]
    unusable: list[dict]


def select_part(sessions: Sequence[Session], part: int, n_parts: int) -> list[Session]:
    """Sessions of ``--part part/n_parts`` (1-based): every n-th session by sorted id."""
    check_part(part, n_parts)
    ordered = sorted(sessions, key=lambda s: s.id)
    return ordered[part - 1 :: n_parts]


def index_file_name(part: int = 1, n_parts: int = 1) -> str:
    """``index.jsonl`` for a whole build, a partial index for ``--part``."""
    return INDEX_NAME if n_parts == 1 else partial_index_name(part, n_parts)


def report_file_name(part: int = 1, n_parts: int = 1) -> str:
    """``build_report.json`` for a whole build, a per-part report for ``--part``."""
    return BUILD_REPORT_NAME if n_parts == 1 else f"build_report.{part_tag(part, n_parts)}.json"


def finished_file_name(part: int = 1, n_parts: int = 1) -> str:
    """The marker a build writes once it ran to the end (``build.finished`` or per part)."""
    return "build.finished" if n_parts == 1 else f"build.{part_tag(part, n_parts)}.finished"


def existing_entries(out_dir: Path, index_name: str) -> dict[str, IndexEntry]:
    """Entries from ``index.jsonl`` and this build's own (partial) index, the latter winning."""
    entries: dict[str, IndexEntry] = {}
    for name in dict.fromkeys([INDEX_NAME, index_name]):
        path = out_dir / name
        if path.is_file():
            entries.update({e.id: e for e in read_index_file(path)})
    return entries


def is_up_to_date(entry: IndexEntry | None, session: Session, config: BuildConfig, out_dir: Path) -> bool:
    """True when the entry was built from the same inputs and config and its shards exist."""
    if entry is None:
        return False
    if entry.input_fingerprint != input_fingerprint(session):
        return False
    if entry.config_fingerprint != config.fingerprint():
        return False
    return all(
        (out_dir / s.name).is_file() and (out_dir / s.name).stat().st_size == s.bytes
        for s in entry.shards
    )


def plan_build(
    sessions: Sequence[Session],
    out_dir: Path,
    config: BuildConfig,
    entries: dict[str, IndexEntry],
    force: bool = False,
) -> BuildPlan:
    """Split sessions into to-build / up-to-date / unusable (with reasons)."""
    plan = BuildPlan([], [], [])
    for session in sessions:
        if session.problems or not session.has_media:
            reason = "; ".join(session.problems) or "audio missing for a speaker"
            plan.unusable.append({"id": session.id, "status": "unusable", "reason": reason})
        elif not force and is_up_to_date(entries.get(session.id), session, config, out_dir):
            plan.skipped.append({"id": session.id, "status": "skipped", "reason": "up to date"})
        else:
            plan.to_build.append(session)
    return plan


def remove_partials(out_dir: Path, sessions: Iterable[Session]) -> list[str]:
    """Delete leftover ``*.tar.partial`` files of these sessions (from a killed build)."""
    removed = []
    for session in sessions:
        for path in out_dir.glob(f"{session.slug}-*.tar{PARTIAL_SUFFIX}"):
            path.unlink()
            removed.append(path.name)
    return removed
