"""Session-level, language-stratified splits and k folds (``splits.json``).

Sessions (never windows) are spread over 10 groups: within each language, sessions
are shuffled by a seeded generator and dealt round-robin, the dealing position carried
from one language to the next, so every group holds ~10% of every language and of the
whole. Fold k tests on group k, validates on group k+1 (mod 10) and trains on the other
8: 80/10/10 in every fold, test sets disjoint across folds (at most 10 folds). One fold
is the single 80/10/10 split. The same sessions and seed give the same file, byte for
byte. Corpora with fewer than 10 sessions get one group per session (at least 3), and
the file says that the proportions are then not 80/10/10.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vapdata import __version__
from vapdata.constants import SPLITS_NAME
from vapdata.errors import InputError
from vapdata.fsutil import atomic_write_bytes

N_GROUPS = 10
MIN_SESSIONS = 3  # one each for train, validation and test
SPLITS = ("train", "val", "test")
FORMAT = "vapdata-splits"
FORMAT_VERSION = 1
UNKNOWN_LANGUAGE = "unknown"


class SplitError(InputError, ValueError):
    """Splits cannot be made or read; the message says why and what to do."""


@dataclass(frozen=True)
class SplitSession:
    """What splitting needs to know about a session."""

    id: str
    language: str | None
    hours: float


def sessions_from_index(shards_dir: str | os.PathLike) -> list[SplitSession]:
    """The built sessions listed in ``<shards_dir>/index.jsonl``."""
    from vapdata.index import read_index

    return [SplitSession(e.id, e.language, e.duration_s / 3600) for e in read_index(shards_dir)]


def sessions_from_scan(path: str | os.PathLike) -> list[SplitSession]:
    """The usable sessions of a ``vapdata scan --json`` inventory."""
    report = json.loads(Path(path).read_text(encoding="utf-8"))
    if report.get("format") != "vapdata-scan":
        raise SplitError(f"{path} is not a `vapdata scan --json` inventory")
    return [
        SplitSession(r["id"], r.get("language"), (r.get("duration_s") or 0.0) / 3600)
        for r in report["sessions"]
        if r.get("usable")
    ]


def assign_groups(sessions: list[SplitSession], seed: int = 0) -> list[list[str]]:
    """Session ids dealt into language-stratified groups (10, or one per session if fewer)."""
    ids = [s.id for s in sessions]
    if len(set(ids)) != len(ids):
        raise SplitError("a session id appears twice; splits need unique sessions")
    if len(sessions) < MIN_SESSIONS:
        raise SplitError(
            f"only {len(sessions)} session(s): session-level train/validation/test splits "
            f"need at least {MIN_SESSIONS}; add sessions before making splits"
        )
    n_groups = min(N_GROUPS, len(sessions))
    by_language: dict[str, list[str]] = defaultdict(list)
    for s in sessions:
        by_language[s.language or UNKNOWN_LANGUAGE].append(s.id)
    rng = np.random.default_rng(seed)
    groups: list[list[str]] = [[] for _ in range(n_groups)]
    position = 0
    for language in sorted(by_language):
        members = sorted(by_language[language])
        for index in rng.permutation(len(members)):
            groups[position % n_groups].append(members[index])
            position += 1
    return [sorted(g) for g in groups]


def make_folds(groups: list[list[str]], n_folds: int) -> list[dict[str, list[str]]]:
    """Fold k: test = group k, val = group k+1, train = the rest."""
    n_groups = len(groups)
    if not 1 <= n_folds <= n_groups:
        raise SplitError(
            f"--folds {n_folds}: with {n_groups} groups at most {n_groups} folds have "
            f"disjoint test sets; choose 1 to {n_groups}"
        )
    folds = []
    for k in range(n_folds):
        val = (k + 1) % n_groups
        train = sorted(
            sid for g, members in enumerate(groups) if g not in (k, val) for sid in members
        )
        folds.append({"fold": k, "train": train, "val": list(groups[val]), "test": list(groups[k])})
    return folds


def make_splits(
    sessions: list[SplitSession], n_folds: int = 1, seed: int = 0, source: dict | None = None
) -> dict:
    """The content of ``splits.json`` (deterministic: sorted, no timestamps)."""
    groups = assign_groups(sessions, seed)
    warnings = []
    if len(groups) < N_GROUPS:
        warnings.append(
            f"only {len(sessions)} sessions (fewer than {N_GROUPS}): one group per session, "
            "so each fold has 1 test and 1 validation session and the proportions are not "
            "80/10/10"
        )
    group_of = {sid: g for g, members in enumerate(groups) for sid in members}
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool_version": __version__,
        "seed": seed,
        "n_folds": n_folds,
        "n_groups": len(groups),
        "source": source or {},
        "warnings": warnings,
        "sessions": {
            s.id: {"language": s.language, "hours": round(s.hours, 6), "group": group_of[s.id]}
            for s in sorted(sessions, key=lambda s: s.id)
        },
        "groups": groups,
        "folds": make_folds(groups, n_folds),
    }


def write_splits(path: str | os.PathLike, splits: dict) -> Path:
    """Write ``splits.json`` atomically with stable formatting."""
    text = json.dumps(splits, indent=2, sort_keys=True, ensure_ascii=False) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))
    return Path(path)


def file_provenance(kind: str, path: str | os.PathLike) -> dict:
    """Which file the sessions came from, with its checksum."""
    data = Path(path).read_bytes()
    return {"kind": kind, "file": Path(path).name, "sha256": hashlib.sha256(data).hexdigest()}


# --- reading (model side) --------------------------------------------------------------


def load_splits(path: str | os.PathLike) -> dict:
    """Read ``splits.json`` (a file, or a shard directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / SPLITS_NAME
    if not path.is_file():
        raise SplitError(f"no {SPLITS_NAME} at {path}: run `vapdata splits --shards DIR` first")
    splits = json.loads(path.read_text(encoding="utf-8"))
    if splits.get("format") != FORMAT or splits.get("format_version") != FORMAT_VERSION:
        raise SplitError(
            f"{path}: not a version-{FORMAT_VERSION} {SPLITS_NAME}; remake it with `vapdata splits`"
        )
    return splits


def sessions_for(splits: dict, split: str = "train", fold: int = 0) -> list[str]:
    """Session ids of ``split`` ("train", "val"/"validation", "test") in ``fold``."""
    split = "val" if split == "validation" else split
    if split not in SPLITS:
        raise SplitError(f"unknown split {split!r}; choose train, val or test")
    if not 0 <= fold < splits["n_folds"]:
        raise SplitError(
            f"fold {fold} does not exist: splits.json has folds 0..{splits['n_folds'] - 1}"
        )
    return list(splits["folds"][fold][split])


# --- the table ---------------------------------------------------------------------------


def split_table(splits: dict) -> str:
    """Per fold and split: sessions and hours per language, and the total."""
    sessions = splits["sessions"]
    languages = sorted({s["language"] or UNKNOWN_LANGUAGE for s in sessions.values()})
    header = ["fold", "split", *languages, "total"]
    rows = [header]
    for fold in splits["folds"]:
        for split in SPLITS:
            cells = []
            for language in [*languages, None]:
                members = [
                    sessions[sid]
                    for sid in fold[split]
                    if language is None
                    or (sessions[sid]["language"] or UNKNOWN_LANGUAGE) == language
                ]
                hours = sum(m["hours"] for m in members)
                cells.append(f"{len(members)} / {hours:.2f} h")
            rows.append([str(fold["fold"]), split, *cells])
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines) + "\n(cells: sessions / hours)"
