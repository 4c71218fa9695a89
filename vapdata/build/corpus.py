"""A corpus build: ``-j`` worker processes, resumption, the index and the JSON report.

:func:`build_corpus` builds (or brings up to date) every session of a ``--part``: a
session whose input and config fingerprints match its index entry is skipped (``force``
rebuilds), a failed session is recorded with its reason and never stops the others, and
the index is rewritten after every finished session so a killed build loses only the
sessions in flight. One build per shard directory runs at a time (:mod:`.lock`). The
report says whether the build ``finished``; a full disk stops it (``stop_reason``) after
cleaning up the session that hit it, and a rerun after freeing space carries on.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from vapdata import __version__
from vapdata.build.config import BuildConfig, BuildConfigFile
from vapdata.build.lock import BuildLock
from vapdata.build.plan import (
    existing_entries,
    finished_file_name,
    index_file_name,
    plan_build,
    remove_partials,
    report_file_name,
    select_part,
)
from vapdata.build.session_build import SessionResult, build_session
from vapdata.constants import BUILD_CONFIG_NAME
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import read_index_file, write_index_file
from vapdata.session import Session

log = logging.getLogger(__name__)

SessionBuilder = Callable[[Session, Path, BuildConfig, bool], SessionResult]
STATUSES = ("ok", "skipped", "unusable", "failed", "not built")


def _default_builder(session: Session, out_dir: Path, config: BuildConfig, progress: bool) -> SessionResult:
    return build_session(session, out_dir, config, progress=progress)


def is_disk_full(error: BaseException) -> bool:
    """True for "no space left on device" (and "disk quota exceeded")."""
    return isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)


def _run_one(builder: SessionBuilder, session: Session, out_dir: Path, config: BuildConfig,
             progress: bool) -> SessionResult | dict:
    """Build one session; failures come back as a report record (never raise)."""
    started = time.perf_counter()
    try:
        return builder(session, out_dir, config, progress)
    except Exception as error:  # noqa: BLE001 - a bad session must not stop the corpus
        record = {
            "id": session.id,
            "status": "failed",
            "reason": f"{type(error).__name__}: {error}",
            "traceback": traceback.format_exc(limit=8),
            "seconds": round(time.perf_counter() - started, 3),
        }
        if is_disk_full(error):
            record["disk_full"] = True
        return record


@dataclass
class BuildOutcome:
    """The whole build: per-session records, where the index and report were written, and
    why it stopped before the end (None when it finished)."""

    records: list[dict]
    index_path: Path
    report_path: Path
    stop_reason: str | None = None

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.records if r["status"] == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failed and self.stop_reason is None

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.records)


def build_corpus(
    sessions: Sequence[Session],
    out_dir: str | os.PathLike,
    config: BuildConfig | None = None,
    jobs: int = 1,
    part: tuple[int, int] = (1, 1),
    force: bool = False,
    progress: bool = True,
    builder: SessionBuilder = _default_builder,
    provenance: dict | None = None,
    wait: bool = False,
) -> BuildOutcome:
    """Build (or bring up to date) every session of this part; see the module doc.

    Raises BuildLockedError when another build holds ``out_dir`` (``wait`` waits for it).
    """
    config = config or BuildConfig()
    provenance = provenance or {}
    with BuildLock(out_dir, part, command=provenance.get("command", ""), wait=wait) as lock:
        corpus = CorpusBuild(Path(out_dir), config, part, provenance)
        if lock.took_over is not None:
            corpus.notes.append(f"took over the lock of a build that is gone ({lock.took_over.describe()})")
        return corpus.run(sessions, jobs, force, progress, builder)


class CorpusBuild:
    """The state of one corpus build: its records, its (partial) index and its report."""

    def __init__(self, out_dir: Path, config: BuildConfig, part: tuple[int, int], provenance: dict) -> None:
        self.out_dir, self.config, self.part, self.provenance = out_dir, config, part, provenance
        self.index_path = out_dir / index_file_name(*part)
        self.report_path = out_dir / report_file_name(*part)
        self.finished_path = out_dir / finished_file_name(*part)
        self.fingerprint = config.fingerprint()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.records: list[dict] = []
        self.notes: list[str] = []
        self.stop_reason: str | None = None
        self.own_index = {e.id: e for e in read_index_file(self.index_path)} if self.index_path.is_file() else {}

    def run(self, sessions: Sequence[Session], jobs: int, force: bool, progress: bool,
            builder: SessionBuilder) -> BuildOutcome:
        """Plan, build every session to build, write the index, the report and the marker."""
        mine = select_part(sessions, *self.part)
        self._note_interrupted_build()
        self.finished_path.unlink(missing_ok=True)
        remove_partials(self.out_dir, mine)
        plan = plan_build(mine, self.out_dir, self.config, existing_entries(self.out_dir, self.index_path.name), force)
        _write_json(self.out_dir / BUILD_CONFIG_NAME, BuildConfigFile(self.config, **self.provenance).to_dict())
        self.records = plan.skipped + plan.unusable
        self._write_report(finished=False)
        overall = tqdm(total=len(plan.to_build), desc="sessions", unit="session", disable=not progress)
        for result in _results(builder, plan.to_build, self.out_dir, self.config, jobs, progress,
                               lambda: self.stop_reason is not None):
            self._finish(result)
            overall.update(1)
        overall.close()
        done = {r["id"] for r in self.records}
        self.records += [{"id": s.id, "status": "not built", "reason": f"build stopped: {self.stop_reason}"}
                         for s in plan.to_build if s.id not in done]
        if self.stop_reason is None and not self.index_path.is_file():
            self._write_index()
        self._write_report(finished=self.stop_reason is None)
        if self.stop_reason is None:
            self._write_marker()
        return self._outcome()

    def _outcome(self) -> BuildOutcome:
        return BuildOutcome(_sorted(self.records), self.index_path, self.report_path, self.stop_reason)

    def _finish(self, result: SessionResult | dict) -> None:
        """Record one session's result: index entry (atomically rewritten) and report."""
        if isinstance(result, SessionResult):
            self.own_index[result.entry.id] = result.entry
            if self._write_index():
                self.records.append(result.report)
            else:
                del self.own_index[result.entry.id]
                self.records.append({"id": result.entry.id, "status": "failed",
                                     "reason": f"its index entry could not be written: {self.stop_reason}"})
        else:
            self.records.append(result)
            if result.get("disk_full"):
                self._stop(f"disk full while building {result['id']} ({result['reason']})")
        self._write_report(finished=False)

    def _stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
            log.error("stopping the build of %s: %s", self.out_dir, reason)

    def _write_or_stop(self, path: Path, write: Callable[[], object]) -> bool:
        """Run ``write`` (which writes ``path``); False (and the build stops) when the disk is full."""
        try:
            write()
            return True
        except OSError as error:
            if not is_disk_full(error):
                raise
            self._stop(f"disk full while writing {path.name} ({error})")
            return False

    def _write_index(self) -> bool:
        """Rewrite this build's index; False (and the build stops) when the disk is full."""
        return self._write_or_stop(
            self.index_path, lambda: write_index_file(self.index_path, list(self.own_index.values()))
        )

    def _write_report(self, finished: bool) -> None:
        outcome = self._outcome()
        report = {
            "tool_version": __version__,
            "started": self.started,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "finished": finished,
            "stop_reason": self.stop_reason,
            "notes": self.notes,
            "part": list(self.part),
            "config_fingerprint": self.fingerprint,
            "summary": {s: outcome.count(s) for s in STATUSES},
            "sessions": outcome.records,
            **self.provenance,
        }
        self._write_or_stop(self.report_path, lambda: _write_json(self.report_path, report))

    def _write_marker(self) -> None:
        """The ``build.finished`` marker; a full disk turns the build into a stopped one."""
        marker = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "report": self.report_path.name}
        if not self._write_or_stop(self.finished_path, lambda: _write_json(self.finished_path, marker)):
            self._write_report(finished=False)

    def _note_interrupted_build(self) -> None:
        """Note (report and log) that the previous build of this part never finished."""
        previous = read_report(self.report_path)
        if previous is not None and previous.get("finished") is False:
            note = (f"the previous build (started {previous.get('started')}) did not finish "
                    f"({previous.get('stop_reason') or 'interrupted'}); its sessions in flight are rebuilt")
            log.warning("%s: %s", self.out_dir, note)
            self.notes.append(note)


def read_report(path: Path) -> dict | None:
    """A build report or other JSON file of a build (None when absent or unreadable)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return None


def _results(builder, sessions, out_dir, config, jobs, progress,
             should_stop: Callable[[], bool]) -> Iterator[SessionResult | dict]:
    """Results in completion order, in this process (jobs=1) or in ``jobs`` processes;
    once ``should_stop()`` no new session starts (those running are still collected)."""
    if jobs <= 1 or len(sessions) <= 1:
        for session in sessions:
            if should_stop():
                return
            yield _run_one(builder, session, out_dir, config, progress)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending = {pool.submit(_run_one, builder, s, out_dir, config, progress) for s in sessions}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                if not future.cancelled():
                    yield future.result()
            if should_stop():
                for future in pending:
                    future.cancel()


def _sorted(records: list[dict]) -> list[dict]:
    return sorted(records, key=lambda r: r["id"])


def _write_json(path: Path, value: object) -> None:
    atomic_write_bytes(path, (json.dumps(value, indent=1, sort_keys=True, default=str) + "\n").encode())
