"""Checks of a shard directory against its index (what `vapdata verify` reports).

:func:`verify_entry` re-reads one session's shards: presence, size and sha256 against the
index, every sample decoded, sample counts, chunk order and the chunk layout.
:func:`stray_files` lists shards the index does not know and leftovers of killed builds,
:func:`unfinished_builds` builds that were killed, stopped or are still running, and
:func:`never_built` the usable sessions of the corpus that have no index entry.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from vapdata.constants import BUILD_CONFIG_NAME
from vapdata.index import IndexEntry
from vapdata.shards import PARTIAL_SUFFIX, ShardFormatError, decode_sample
from vapdata.shards.tario import iter_checked_samples


def verify_entry(shards_dir: Path, entry: IndexEntry) -> list[str]:
    """Problems of one session: missing/changed shards, undecodable or inconsistent samples."""
    problems = []
    layout = entry.chunk_layout
    chunk_indices = []
    for shard in entry.shards:
        try:
            for sample in iter_checked_samples(shards_dir / shard.name, shard, sha256=True):
                chunk = decode_sample(sample)
                chunk_indices.append(chunk.meta.chunk_index)
                if chunk.meta.session != entry.id:
                    problems.append(f"{sample['__key__']}: belongs to {chunk.meta.session}")
        except (ShardFormatError, ValueError, OSError) as error:
            problems.append(f"{shard.name}: {error}")
    if not problems and chunk_indices != list(range(entry.n_samples)):
        problems.append(f"chunk indices {chunk_indices[:5]}... are not 0..{entry.n_samples - 1}")
    if not problems and len(layout.chunks(entry.n_frames)) != entry.n_samples:
        problems.append(f"{entry.n_samples} chunks, the layout gives {len(layout.chunks(entry.n_frames))}")
    return problems


def stray_files(shards_dir: Path, entries: Iterable[IndexEntry]) -> list[str]:
    """Shards no index entry lists and leftovers of killed builds."""
    listed = {s.name for e in entries for s in e.shards}
    out = [f"{p.name}: not in the index" for p in sorted(shards_dir.glob("*.tar")) if p.name not in listed]
    out += [f"{p.name}: unfinished shard of an interrupted build (rebuild that session)"
            for p in sorted(shards_dir.glob(f"*{PARTIAL_SUFFIX}"))]
    return out


def unfinished_builds(shards_dir: Path) -> list[str]:
    """Builds of this directory (whole or ``--part``) that are running or did not finish.

    Each build writes ``finished: false`` in its report when it starts and ``true`` plus
    its ``build.finished`` marker at the end; a report still false with no live lock is a
    build that was killed or stopped (disk full).
    """
    from vapdata.build.corpus import read_report
    from vapdata.build.lock import lock_name, read_holder
    from vapdata.build.plan import finished_file_name

    out = []
    for path in sorted(shards_dir.glob("build_report*.json")):
        report = read_report(path)
        if report is None or "finished" not in report:
            continue  # unreadable, or written before builds recorded it
        part = tuple(report.get("part", (1, 1)))
        holder = read_holder(shards_dir / lock_name(*part))
        if holder is not None and holder.alive():
            out.append(f"{path.name}: a build is still running ({holder.describe()})")
        elif not report["finished"] or not (shards_dir / finished_file_name(*part)).is_file():
            reason = report.get("stop_reason") or "interrupted: the process was killed or crashed"
            out.append(f"{path.name}: the build started {report.get('started')} did not finish "
                       f"({reason}); run the same build command again")
    return out


def never_built(shards_dir: Path, entries: Iterable[IndexEntry]) -> list[str]:
    """Usable sessions of the corpus the build read (``build_config.json``) with no index entry.

    Empty when the build config does not say which corpus it read or that folder is gone.
    """
    from vapdata.build.config import read_build_config
    from vapdata.corpora import discover

    if not (shards_dir / BUILD_CONFIG_NAME).is_file():
        return []
    build = read_build_config(shards_dir)
    corpus, root, manifest = build.corpus, build.root, build.manifest
    if not corpus or not root or not Path(root).is_dir():
        return []
    built = {entry.id for entry in entries}
    return [f"{session.id}: in the {corpus} corpus at {root} but not in the index (never built, "
            "or its build failed: see the build report)"
            for session in discover(corpus, root, manifest)
            if session.id not in built and session.has_media and not session.problems]
