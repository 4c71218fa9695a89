"""Inventory of a corpus folder: what `vapdata scan` prints and writes.

For every session found: language, layout, which streams and annotations exist, which
VA sources are usable, what is missing, and why it cannot be built (if so). Files are
probed (:mod:`vapdata.corpora.probe`), so an unreadable file makes a session unusable
here, not only at build time. Missing sessions and files are normal and reported, never
raised. The JSON form is what `vapdata splits --scan FILE` reads.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from vapdata import __version__
from vapdata.corpora import discover
from vapdata.corpora.checks import missing_files
from vapdata.corpora.noxi import NOXI_SITES, NOXIJ_RANGE
from vapdata.corpora.probe import check_session_files
from vapdata.session import Session
from vapdata.va import available_sources

SCAN_FORMAT_VERSION = 1
UNKNOWN_LANGUAGE = "unknown"


@dataclass
class SessionReport:
    """One row of the inventory."""

    id: str
    original_name: str
    layout: str
    language: str | None
    site: str | None
    release_split: str | None
    duration_s: float | None
    streams: dict[str, dict]
    va_sources: list[str]
    missing: list[str]
    problems: list[str]
    notes: list[str]

    @property
    def usable(self) -> bool:
        return not self.problems and bool(self.va_sources)


@dataclass
class ScanReport:
    """All sessions of one corpus under one root, plus a summary."""

    corpus: str
    root: str
    sessions: list[SessionReport]
    not_found: list[str] = field(default_factory=list)  # public session ids absent here

    def summary(self) -> dict:
        usable = [s for s in self.sessions if s.usable]
        languages = Counter(s.language or UNKNOWN_LANGUAGE for s in self.sessions)
        return {
            "sessions": len(self.sessions),
            "usable": len(usable),
            "unusable": len(self.sessions) - len(usable),
            "usable_hours": round(sum(s.duration_s or 0.0 for s in usable) / 3600, 4),
            "languages": dict(sorted(languages.items())),
            "not_found": len(self.not_found),
        }

    def to_json(self) -> dict:
        """Deterministic JSON (sorted sessions, provenance, no timestamps)."""
        rows = []
        for s in self.sessions:
            row = dict(s.__dict__)
            row["usable"] = s.usable
            rows.append(row)
        return {
            "format": "vapdata-scan",
            "format_version": SCAN_FORMAT_VERSION,
            "tool_version": __version__,
            "corpus": self.corpus,
            "root": self.root,
            "summary": self.summary(),
            "not_found": self.not_found,
            "sessions": rows,
        }


def _streams(session: Session) -> dict[str, dict]:
    out = {}
    for speaker in session.speakers:
        out[speaker.role] = {
            "audio": speaker.audio.name if speaker.audio else None,
            "video": speaker.video.name if speaker.video else None,
            "annotations": {k: len(v) for k, v in sorted(speaker.annotations.items())},
            "transcript": speaker.transcript is not None,
            "vad_txt": speaker.vad_txt is not None,
            "features": len(speaker.features),
        }
    return out


def report_session(session: Session, scheme: str | None = None) -> SessionReport:
    """The inventory row of one Session (media headers and VA files, not media samples)."""
    checks = check_session_files(session, scheme)
    notes = list(session.notes) + checks.notes
    problems = list(session.problems) + checks.problems
    duration = None if checks.duration_s is None else round(checks.duration_s, 3)
    sources = available_sources(session, scheme)
    if not sources:
        problems.append("no VA source (no annotation, transcript, vad_*.txt or audio)")
    return SessionReport(
        id=session.id,
        original_name=session.original_name,
        layout=session.layout,
        language=session.language,
        site=session.site,
        release_split=session.release_split,
        duration_s=duration,
        streams=_streams(session),
        va_sources=sources,
        missing=missing_files(session),
        problems=problems,
        notes=notes,
    )


def public_session_ids(corpus: str) -> list[str]:
    """Ids of the publicly listed sessions of NoXi (001-084) or NoXi+J (085-150)."""
    if corpus == "noxi":
        first, last = NOXI_SITES["Paris"][0], NOXI_SITES["Augsburg"][1]
    elif corpus == "noxij":
        first, last = NOXIJ_RANGE
    else:
        return []
    return [f"{corpus}/{n:03d}" for n in range(first, last + 1)]


def scan(
    corpus: str,
    root: str | os.PathLike,
    manifest: str | os.PathLike | None = None,
    scheme: str | None = None,
) -> ScanReport:
    """Discover ``corpus`` under ``root`` and describe every session found."""
    sessions = discover(corpus, root, manifest)
    reports = [report_session(s, scheme) for s in sessions]
    found = {s.id for s in sessions}
    not_found = [sid for sid in public_session_ids(corpus) if sid not in found]
    return ScanReport(corpus, str(Path(root)), reports, not_found)


def format_table(report: ScanReport) -> str:
    """The inventory as a fixed-width text table plus a summary line."""
    header = ("session", "folder", "layout", "lang", "duration", "A/V exp", "A/V nov", "VA", "status")  # fmt: skip
    rows = [header]
    for s in report.sessions:
        av = [_av(s.streams[role]) for role in s.streams]
        status = "ok" if s.usable else "UNUSABLE: " + "; ".join(s.problems)
        if s.usable and s.missing:
            status = "ok (missing " + ", ".join(s.missing) + ")"
        hours = _clock(s.duration_s)
        rows.append(
            (s.id, s.original_name, s.layout, s.language or "?", hours, *av,
             (s.va_sources or ["-"])[0], status)
        )  # fmt: skip
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(header) - 1)]
    lines = [
        "  ".join(str(c).ljust(w) for c, w in zip(r, widths)) + "  " + str(r[-1]) for r in rows
    ]
    summary = report.summary()
    languages = ", ".join(f"{k} {v}" for k, v in summary["languages"].items()) or "none"
    lines.append("")
    lines.append(
        f"{summary['sessions']} sessions found, {summary['usable']} usable "
        f"({summary['usable_hours']:.2f} h), {summary['unusable']} unusable; languages: {languages}"
    )
    if report.not_found:
        lines.append(
            f"{len(report.not_found)} publicly listed sessions not found under {report.root}"
        )
    return "\n".join(lines)


def _clock(seconds: float | None) -> str:
    """H:MM:SS, or "-" when unknown."""
    if seconds is None:
        return "-"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"


def _av(streams: dict) -> str:
    return ("A" if streams["audio"] else "-") + ("V" if streams["video"] else "-")
