"""`vapdata verify SHARDS`: re-check every shard against the index and decode every sample."""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import CommandError, existing_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", type=existing_dir, help="shard directory with index.jsonl")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def verify_entry(shards_dir: Path, entry) -> list[str]:
    """Problems of one session: missing/changed shards, undecodable or inconsistent samples."""
    from vapdata.shards import (
        ChunkLayout,
        ShardFormatError,
        decode_sample,
        file_sha256,
        iter_shard_samples,
    )

    problems = []
    layout = ChunkLayout(**entry.extra["chunk_layout"]) if "chunk_layout" in entry.extra else None
    chunk_indices = []
    for shard in entry.shards:
        path = shards_dir / shard.name
        if not path.is_file():
            problems.append(f"{shard.name}: missing")
            continue
        if path.stat().st_size != shard.bytes or file_sha256(path) != shard.sha256:
            problems.append(f"{shard.name}: size or sha256 differs from the index")
            continue
        count = 0
        try:
            for sample in iter_shard_samples(path):
                chunk = decode_sample(sample)
                count += 1
                chunk_indices.append(chunk.meta["chunk_index"])
                if chunk.meta["session"] != entry.id:
                    problems.append(f"{sample['__key__']}: belongs to {chunk.meta['session']}")
        except (ShardFormatError, ValueError, OSError) as error:
            problems.append(f"{shard.name}: {error}")
            continue
        if count != shard.samples:
            problems.append(f"{shard.name}: {count} samples, the index says {shard.samples}")
    if not problems and chunk_indices != list(range(entry.n_samples)):
        problems.append(f"chunk indices {chunk_indices[:5]}... are not 0..{entry.n_samples - 1}")
    if not problems and layout is not None and len(layout.chunks(entry.n_frames)) != entry.n_samples:
        problems.append(f"{entry.n_samples} chunks, the layout gives {len(layout.chunks(entry.n_frames))}")
    return problems


def stray_files(shards_dir: Path, entries) -> list[str]:
    """Shards no index entry lists and leftovers of killed builds."""
    from vapdata.shards import PARTIAL_SUFFIX

    listed = {s.name for e in entries for s in e.shards}
    out = [f"{p.name}: not in the index" for p in sorted(shards_dir.glob("*.tar")) if p.name not in listed]
    out += [f"{p.name}: unfinished shard of an interrupted build (rebuild that session)"
            for p in sorted(shards_dir.glob(f"*{PARTIAL_SUFFIX}"))]
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from vapdata.index import SessionIndexError, read_index

    try:
        entries = read_index(args.shards)
    except (FileNotFoundError, SessionIndexError) as error:
        raise CommandError(str(error)) from None
    bad = 0
    for entry in tqdm(entries, desc="verify", unit="session", disable=args.no_progress):
        problems = verify_entry(Path(args.shards), entry)
        bad += bool(problems)
        for problem in problems:
            print(f"FAIL {entry.id}: {problem}")
    strays = stray_files(Path(args.shards), entries)
    for stray in strays:
        print(f"WARN {stray}")
    shards = sum(len(e.shards) for e in entries)
    samples = sum(e.n_samples for e in entries)
    print(f"{len(entries) - bad}/{len(entries)} sessions ok ({shards} shards, {samples} samples)")
    return 1 if bad else 0
