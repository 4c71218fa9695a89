"""Splits: session-level, disjoint, 80/10/10, language-stratified, deterministic, tiny corpora."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from vapdata.cli import main
from vapdata.index import IndexEntry, write_index
from vapdata.splits import (
    SplitError,
    SplitSession,
    assign_groups,
    load_splits,
    make_splits,
    sessions_for,
    write_splits,
)

LANGUAGES = {"fr": 21, "en": 37, "de": 19, "ar": 3, "ja": 48, "zh": 18, None: 4}


def corpus() -> list[SplitSession]:
    sessions, n = [], 0
    for language, count in LANGUAGES.items():
        for _ in range(count):
            n += 1
            sessions.append(SplitSession(f"noxi/{n:03d}", language, 0.3 + (n % 5) * 0.1))
    return sessions


def test_groups_are_stratified_by_language():
    sessions = corpus()
    groups = assign_groups(sessions, seed=3)
    language = {s.id: s.language for s in sessions}
    sizes = [len(g) for g in groups]
    assert len(groups) == 10 and max(sizes) - min(sizes) <= 1
    for lang, count in LANGUAGES.items():
        per_group = [sum(language[sid] == lang for sid in g) for g in groups]
        assert sum(per_group) == count
        assert max(per_group) - min(per_group) <= 1, (lang, per_group)


@pytest.mark.parametrize("n_folds", [1, 4, 10])
def test_folds_are_disjoint_cover_everything_and_80_10_10(n_folds):
    sessions = corpus()
    splits = make_splits(sessions, n_folds=n_folds, seed=1)
    everyone = {s.id for s in sessions}
    tests = []
    for fold in splits["folds"]:
        train, val, test = (set(fold[k]) for k in ("train", "val", "test"))
        assert not (train & val or train & test or val & test)
        assert train | val | test == everyone
        n = len(everyone)
        assert abs(len(test) - n / 10) <= 1 and abs(len(val) - n / 10) <= 1
        assert abs(len(train) - 0.8 * n) <= 2
        tests.append(test)
    union = set().union(*tests)
    assert len(union) == sum(len(t) for t in tests)  # test sets disjoint across folds


def test_every_test_set_has_each_language_in_proportion():
    splits = make_splits(corpus(), n_folds=4, seed=0)
    language = {sid: s["language"] for sid, s in splits["sessions"].items()}
    for fold in splits["folds"]:
        counts = Counter(language[sid] for sid in fold["test"])
        for lang, total in LANGUAGES.items():
            assert abs(counts.get(lang, 0) - total / 10) < 1


def test_deterministic_and_order_independent(tmp_path):
    sessions = corpus()
    a = write_splits(tmp_path / "a.json", make_splits(sessions, 4, seed=7))
    b = write_splits(tmp_path / "b.json", make_splits(list(reversed(sessions)), 4, seed=7))
    assert a.read_bytes() == b.read_bytes()
    other = make_splits(sessions, 4, seed=8)
    assert other["groups"] != json.loads(a.read_text())["groups"]


def test_tiny_corpora_and_bad_fold_counts():
    tiny = corpus()[:6]
    splits = make_splits(tiny, n_folds=3)
    assert splits["n_groups"] == 6 and "not 80/10/10" in splits["warnings"][0]
    for fold in splits["folds"]:
        assert len(fold["test"]) == 1 and len(fold["val"]) == 1 and len(fold["train"]) == 4
    with pytest.raises(SplitError, match="at least 3"):
        make_splits(corpus()[:2])
    with pytest.raises(SplitError, match="at most 6 folds"):
        make_splits(tiny, n_folds=7)
    with pytest.raises(SplitError, match="at most 10 folds"):
        make_splits(corpus(), n_folds=11)
    with pytest.raises(SplitError, match="twice"):
        make_splits(corpus()[:5] + corpus()[:1])


def index_entries() -> list[IndexEntry]:
    return [
        IndexEntry(id=s.id, corpus="noxi", language=s.language, duration_s=s.hours * 3600,
                   n_frames=int(s.hours * 3600 * 25), va_source="vadtxt")
        for s in corpus()
    ]  # fmt: skip


def test_cli_with_index_writes_next_to_shards_and_prints_table(tmp_path, capsys):
    shards = tmp_path / "shards"
    write_index(shards, index_entries())
    assert main(["splits", "--folds", "4", "--seed", "5", "--shards", str(shards)]) == 0
    printed = capsys.readouterr().out
    assert "fold" in printed and "test" in printed and " ja " in f" {printed} "
    splits = load_splits(shards)
    assert splits["n_folds"] == 4 and splits["source"]["kind"] == "index"
    assert len(sessions_for(splits, "test", 3)) == 15
    assert sessions_for(splits, "validation", 0) == sessions_for(splits, "test", 1)
    with pytest.raises(SplitError):
        sessions_for(splits, "test", 4)
    first = (shards / "splits.json").read_bytes()
    assert main(["splits", "--folds", "4", "--seed", "5", "--shards", str(shards)]) == 0
    assert (shards / "splits.json").read_bytes() == first


def test_cli_with_scan_and_errors(tmp_path, capsys):
    scan = {
        "format": "vapdata-scan",
        "sessions": [
            {"id": f"noxi/{i:03d}", "language": "fr" if i % 2 else "en", "duration_s": 600.0,
             "usable": i != 12}
            for i in range(1, 13)
        ],
    }  # fmt: skip
    path = tmp_path / "scan.json"
    path.write_text(json.dumps(scan))
    assert main(["splits", "--scan", str(path), "--shards", str(tmp_path / "none")]) == 0
    splits = load_splits(tmp_path / "splits.json")
    assert len(splits["sessions"]) == 11 and "noxi/012" not in splits["sessions"]
    assert main(["splits", "--shards", str(tmp_path / "none")]) == 2
    assert "vapdata build" in capsys.readouterr().err
