"""Frozen-frontend feature cache: each frame's frontend output computed once, stored as shards.

Under LoRA or a frozen backbone the pretrained per-frame frontend (TalkNet's visual
frontend, AV-HuBERT's lip ResNet; see :mod:`vapmodel.frontend`) never changes, yet
training recomputes it for every window, i.e. about 20 times per frame and epoch at a
0.5 s stride. ``vapmodel cache`` computes it once per chunk frame and speaker and writes

    CACHE/cache.json                  key (what the features depend on), sessions, dtype
    CACHE/<slug>-NNNNNN.tar           one WebDataset sample per source chunk, same key:
        frontend_<name>.npy           (2, F, C) frontend output <name> (float16, bfloat16
                                      stored as uint16 bits, or float32)
        audio.flac mask.npy va.npy meta.json   copied from the source sample

so the cached loader never decodes video. The key holds the backbone name and options,
the sha256 of every checkpoint file, a sha256 of the frontend weights, the frontend's
modules and lead-in, the modality (an audio-only run's frontend sees grey faces) and
the frame rate; each session records the sha256 of its source shards (from the index)
and the name, size, sample count and sha256 of its cache shards. Training and evaluation
with ``data.feature_cache`` refuse a cache whose key or shard fingerprints differ, with a
message naming the difference: never used silently. A damaged cache is found as damaged
shards are (docs/reliability.md, "Damaged feature cache"): an unreadable cache.json or a
missing or resized cache shard before anything is created, a wrong sample count after
the shard is read, undecodable bytes by the sample and member; ``vapmodel cache --verify``
compares every sha256 and computes the damaged sessions again.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from vapdata.index import IndexEntry, ShardInfo, read_index
from vapdata.records import Record, RecordError
from vapdata.shards import (
    SessionShardWriter,
    ShardFormatError,
    decode_sample,
    file_sha256,
    iter_shard_samples,
    session_shards,
)
from vapdata.shards.codecs import (
    ChunkFrames,
    decode_audio,
    decode_meta,
    decoded_member,
    npy_array,
    npy_bytes,
)
from vapdata.shards.meta import SampleMeta
from vapdata.shards.tario import ShardListing, check_shard_file
from vapmodel.config import Config, ConfigError
from vapmodel.data import WindowSpec
from vapmodel.frontend import (
    WindowFeatures,
    chunk_input_features,
    frontend_parameters,
    has_frontend,
    lead_frames,
    pop_frontend_frames,
)
from vapmodel.model import MMVAP, build_model
from vapmodel.runs import tensors_sha256, write_json_file

CACHE_FORMAT = 2  # 2: cache shards recorded with size, samples and sha256
CACHE_INFO = "cache.json"
DTYPES = ("float16", "bfloat16", "float32")
FEATURE_PREFIX = "frontend_"
COPIED_MEMBERS = ("audio.flac", "mask.npy", "va.npy", "meta.json")
MAX_CACHE_SHARD_BYTES = 1 << 30
CACHE_HINT = "the cache is damaged: `vapmodel cache --verify` (same --shards, --config and --out) computes its damaged sessions again"


class CacheError(ConfigError):
    """A feature cache that cannot be built or used for a config; the message names the folder and the fix."""


@dataclass
class CachedChunk(ChunkFrames):
    """One chunk of the cache: frontend outputs (2, F, C) per name instead of faces."""

    key: str
    audio: np.ndarray
    frontend: dict[str, np.ndarray]
    mask: np.ndarray
    va: np.ndarray
    meta: SampleMeta


REBUILD_CACHE = "build the cache again with `vapmodel cache --overwrite`"


@dataclass
class CachedSession(Record):
    """One session of ``cache.json``: its source shards' sha256 (from the index), its cache shards."""

    source_shards: dict[str, str]  # source shard name -> sha256
    cache_shards: list[ShardInfo]  # name, sha256, bytes, samples of each cache shard
    frames: int


@dataclass
class CacheInfo(Record):
    """``cache.json``: what the features depend on (``key``, with its ``format``), their dtype
    and the cached sessions. A cache of another format is refused (its layout is not this one)."""

    UPGRADE_HINT: ClassVar[str] = REBUILD_CACHE

    key: dict[str, Any]
    dtype: str
    sessions: dict[str, CachedSession]

    @classmethod
    def from_dict(cls, data: Any, where: str) -> CacheInfo:
        key = data.get("key") if isinstance(data, dict) else None
        found = key.get("format") if isinstance(key, dict) else None
        if found != CACHE_FORMAT:
            raise RecordError(f"{where}: a cache of format {found}, this toolkit reads format {CACHE_FORMAT}: "
                              f"{REBUILD_CACHE}")  # fmt: skip
        return super().from_dict(data, where)


# --------------------------------------------------------------------------- the key


def check_cacheable(model: MMVAP) -> None:
    """Raise CacheError unless the model has a frozen, causal frontend to cache."""
    backbone = model.backbone
    name = type(backbone).__name__
    if not has_frontend(backbone):
        raise CacheError(f"{name} has no separable frontend: there is nothing to cache")
    if not backbone.causal:
        raise CacheError(f"{name} is non-causal: a cached frontend output would depend on where a window ends")
    if model.config.finetune == "full" or any(p.requires_grad for p in frontend_parameters(backbone)):
        raise CacheError(
            f"model.finetune={model.config.finetune} trains {name}'s frontend, so its features change "
            "while training: use model.finetune=lora or frozen, or drop data.feature_cache"
        )


def frontend_digest(model: MMVAP) -> str:
    """sha256 of the frontend's parameters and buffers (names, shapes, dtypes and bytes)."""
    backbone = model.backbone
    return tensors_sha256((f"{module_name}.{key}", value) for module_name in backbone.frontend_modules
                          for key, value in sorted(backbone.get_submodule(module_name).state_dict().items()))  # fmt: skip


def cache_key(model: MMVAP, config: Config) -> dict[str, Any]:
    """What the cached features depend on (compared field by field when a cache is used)."""
    options = dict(config.backbone.options)
    checkpoints = {k: v for k, v in options.items() if k.endswith("checkpoint") and v}
    backbone = model.backbone
    return {
        "format": CACHE_FORMAT,
        "backbone": config.backbone.name,
        "backbone_options": {k: v for k, v in sorted(options.items()) if k not in checkpoints},
        "checkpoint_sha256": {k: file_sha256(v) for k, v in sorted(checkpoints.items())},
        "frontend_modules": list(backbone.frontend_modules),
        "frontend_lead_frames": lead_frames(backbone),
        "frontend_weights_sha256": frontend_digest(model),
        "modality": config.model.modality,
        "frame_hz": config.data.frame_hz,
    }


def shard_fingerprints(entry: IndexEntry) -> dict[str, str]:
    """Source shard name -> sha256 of one session, as the index records them."""
    return {shard.name: shard.sha256 for shard in entry.shards}


def read_cache_info(cache_dir: Path) -> CacheInfo:
    """cache.json of a cache folder; a CacheError naming it when missing, unreadable or not a cache's."""
    path = Path(cache_dir) / CACHE_INFO
    if not path.is_file():
        raise CacheError(f"{cache_dir} is not a feature cache ({CACHE_INFO} missing): build it with `vapmodel cache`")
    try:
        info = json.loads(path.read_bytes())
    except (ValueError, OSError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise CacheError(f"{path} is unreadable ({type(error).__name__}: {error}); {REBUILD_CACHE}") from None
    try:
        return CacheInfo.from_dict(info, str(path))
    except RecordError as error:
        raise CacheError(str(error)) from None


def cache_listing(cache_dir: Path, info: CacheInfo, entries: Iterable[IndexEntry]) -> ShardListing:
    """The records the loader checks the sessions' cache shards against (sizes, sample counts)."""
    records = {shard.name: shard for e in entries for shard in info.sessions[e.id].cache_shards}
    return ShardListing(records, str(Path(cache_dir) / CACHE_INFO), CACHE_HINT)


def damaged_shards(
    cache_dir: Path, info: CacheInfo, session_id: str, sha256: bool = False, hint: str = CACHE_HINT
) -> list[str]:
    """Problems of one cached session's shards: missing, another size (and sha256), one line each."""
    listing = ShardListing({}, str(Path(cache_dir) / CACHE_INFO), hint)
    problems = []
    for shard in info.sessions[session_id].cache_shards:
        try:
            check_shard_file(Path(cache_dir) / shard.name, shard, sha256, listing)
        except ShardFormatError as error:
            problems.append(str(error))
    return problems


def key_differences(found: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    """Names of the key fields that differ."""
    return sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))


def check_cache(cache_dir: Path, model: MMVAP, config: Config, entries: Iterable[IndexEntry]) -> CacheInfo:
    """The cache's info after checking it fits this model, config and these sessions (else CacheError)."""
    check_cacheable(model)
    info = read_cache_info(cache_dir)
    differ = key_differences(info.key, cache_key(model, config))
    if differ:
        raise CacheError(
            f"{cache_dir} was built for another frontend ({', '.join(differ)} differ): rebuild it with "
            "`vapmodel cache` for this config, or drop data.feature_cache"
        )
    for entry in entries:
        cached = info.sessions.get(entry.id)
        if cached is None:
            raise CacheError(f"{cache_dir} has no features of session {entry.id}: run `vapmodel cache` again to add it")
        if cached.source_shards != shard_fingerprints(entry):
            raise CacheError(
                f"{cache_dir}: the shards of session {entry.id} changed since it was cached (sha256 differs): "
                "rebuild the cache with `vapmodel cache --overwrite`"
            )
        damage = damaged_shards(cache_dir, info, entry.id)
        if damage:
            raise CacheError(damage[0])
    return info


def cached_urls(cache_dir: Path, info: CacheInfo, entries: Iterable[IndexEntry]) -> list[str]:
    """Cache shard paths of the sessions, in session order."""
    return [str(Path(cache_dir) / shard.name) for e in entries for shard in info.sessions[e.id].cache_shards]


# --------------------------------------------------------------------------- samples


def to_storage(value: torch.Tensor, dtype: str) -> np.ndarray:
    """A float tensor as stored: float16/float32 arrays, bfloat16 as its uint16 bit pattern."""
    if dtype == "bfloat16":
        return value.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    return value.to(getattr(torch, dtype)).numpy()


def from_storage(array: np.ndarray, dtype: str) -> np.ndarray:
    """Stored features as float16 (kept half size in loader buffers) or float32."""
    if dtype == "bfloat16":
        return torch.from_numpy(array.view(np.int16)).view(torch.bfloat16).float().numpy()
    return array


def cached_sample(source: dict, features: dict[str, torch.Tensor], dtype: str) -> dict[str, bytes | str]:
    """The cache sample of one source sample: its features plus the members training reads."""
    sample: dict[str, bytes | str] = {"__key__": source["__key__"]}
    sample.update({member: source[member] for member in COPIED_MEMBERS})
    for name, value in features.items():
        sample[f"{FEATURE_PREFIX}{name}.npy"] = npy_bytes(to_storage(value, dtype))
    return sample


class CachedSampleDecoder:
    """Decodes cache samples into :class:`CachedChunk` (the loader's ``decode`` for a cache)."""

    def __init__(self, dtype: str) -> None:
        self.dtype = dtype

    def __call__(self, sample: dict) -> CachedChunk:
        where = f"{sample.get('__url__', 'cache')}: {sample['__key__']}"
        missing = [m for m in COPIED_MEMBERS if m not in sample]
        if missing:
            raise ShardFormatError(f"{where}: missing members {missing}; {CACHE_HINT}")

        def member(name: str, decode: Any) -> Any:  # undecodable bytes: named by shard, sample and member
            return decoded_member(sample, name, decode, where, CACHE_HINT)

        features = {
            name[len(FEATURE_PREFIX) : -len(".npy")]: from_storage(member(name, npy_array), self.dtype)
            for name in sample if name.startswith(FEATURE_PREFIX)
        }  # fmt: skip
        return CachedChunk(
            key=str(sample["__key__"]),
            audio=member("audio.flac", decode_audio),
            frontend=features,
            mask=member("mask.npy", npy_array),
            va=member("va.npy", npy_array),
            meta=decode_meta(sample["meta.json"], where, CACHE_HINT),
        )


@torch.no_grad()
def chunk_frontend(model: MMVAP, chunk: Any) -> dict[str, torch.Tensor]:
    """Frontend outputs (2, F, C) of every frame of a decoded chunk, computed over the chunk."""
    return pop_frontend_frames(model.backbone, chunk_input_features(model, chunk))


# --------------------------------------------------------------------------- building


def cache_session(model: MMVAP, shards_dir: Path, entry: IndexEntry, out: Path, dtype: str) -> CachedSession:
    """Write one session's cache shards (under temporary names until all are written)."""
    slug = entry.shards[0].name.rsplit("-", 1)[0]
    writer = SessionShardWriter(out, slug, MAX_CACHE_SHARD_BYTES)
    try:
        for shard in entry.shards:
            for sample in iter_shard_samples(Path(shards_dir) / shard.name):
                writer.write(cached_sample(sample, chunk_frontend(model, decode_sample(sample)), dtype))
        written = writer.commit()
    except BaseException:
        writer.abort()
        raise
    shards = [ShardInfo(w.name, w.sha256, w.bytes, w.samples) for w in written]
    return CachedSession(shard_fingerprints(entry), shards, entry.n_frames)


_WORKER: dict[str, Any] = {}


def _start_worker(config: dict, threads: int, digest: str) -> None:
    torch.set_num_threads(threads)
    model = prepared_model(Config.from_dict(config))
    if frontend_digest(model) != digest:
        raise CacheError("a cache worker built different frontend weights; set backbone checkpoints or train.seed")
    _WORKER["model"] = model


def _cache_in_worker(shards_dir: Path, entry: IndexEntry, out: Path, dtype: str) -> CachedSession:
    return cache_session(_WORKER["model"], shards_dir, entry, out, dtype)


def prepared_model(config: Config) -> MMVAP:
    """The run's model exactly as training builds it (same seed, so random weights agree), eval mode."""
    import lightning as L

    L.seed_everything(config.train.seed, workers=True, verbose=False)
    return build_model(config).eval()


def start_cache(out: Path, key: dict[str, Any], dtype: str, overwrite: bool) -> CacheInfo:
    """The cache info to continue: an existing one with the same key (resume), or a new one."""
    path = Path(out) / CACHE_INFO
    if path.is_file():
        try:
            info = read_cache_info(out)
        except CacheError:
            if not overwrite:
                raise
            info = CacheInfo({}, dtype, {})  # unreadable (or another format): nothing listed to remove
        if not overwrite:
            differ = key_differences(info.key, key) + (["dtype"] if info.dtype != dtype else [])
            if differ:
                raise CacheError(
                    f"{out} holds a cache for another setup ({', '.join(differ)} differ): "
                    "choose another --out or pass --overwrite"
                )
            return info
        for record in info.sessions.values():
            for shard in record.cache_shards:
                (Path(out) / shard.name).unlink(missing_ok=True)
    info = CacheInfo(key, dtype, {})
    write_json_file(path, info.to_dict())
    return info


def build_cache(
    config: Config, shards_dir: Path, out: Path, dtype: str = "float16", jobs: int = 1,
    overwrite: bool = False, progress: bool = True, sessions: Iterable[str] | None = None, verify: bool = False,
) -> dict[str, Any]:
    """Cache the frontend outputs of the indexed sessions (``sessions``: these ids only);
    resumes where a previous run stopped, and computes again the sessions whose cache shards
    are missing or resized (``verify``: or whose sha256 differs), listed under "damaged"."""
    from tqdm import tqdm

    if dtype not in DTYPES:
        raise CacheError(f"dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    model = prepared_model(config)
    check_cacheable(model)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    info = start_cache(out, cache_key(model, config), dtype, overwrite)
    entries = read_index(shards_dir)
    if sessions is not None:
        wanted = set(sessions)
        entries = [e for e in entries if e.id in wanted]
    damaged = {e.id: damaged_shards(out, info, e.id, verify, f"computing {e.id} again")
               for e in entries if e.id in info.sessions}  # fmt: skip
    todo = [e for e in entries if e.id not in info.sessions
            or info.sessions[e.id].source_shards != shard_fingerprints(e) or damaged.get(e.id)]  # fmt: skip
    bar = tqdm(total=sum(e.n_frames for e in todo), unit="frame", desc="cache", disable=not progress)
    for entry, record in _run_sessions(model, config, shards_dir, todo, out, dtype, jobs):
        info.sessions[entry.id] = record
        write_json_file(out / CACHE_INFO, info.to_dict())
        bar.update(entry.n_frames)
    bar.close()
    return {"sessions": len(entries), "computed": len(todo), "skipped": len(entries) - len(todo), "out": str(out),
            "damaged": [problem for problems in damaged.values() for problem in problems]}  # fmt: skip


def _run_sessions(model: MMVAP, config: Config, shards_dir: Path, todo: list[IndexEntry], out: Path,
                  dtype: str, jobs: int) -> Iterable[tuple[IndexEntry, CachedSession]]:  # fmt: skip
    """(entry, record) per cached session, in this process or in ``jobs`` worker processes."""
    if jobs <= 1 or len(todo) <= 1:
        for entry in todo:
            yield entry, cache_session(model, shards_dir, entry, out, dtype)
        return
    threads = max(1, (os.cpu_count() or 1) // jobs)
    with ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_start_worker,
                             initargs=(config.to_dict(), threads, frontend_digest(model))) as pool:  # fmt: skip
        futures = [(e, pool.submit(_cache_in_worker, shards_dir, e, out, dtype)) for e in todo]
        for entry, future in futures:
            yield entry, future.result()


# --------------------------------------------------------------------------- using a cache


def run_cache(model: MMVAP, config: Config, entries: Iterable[IndexEntry]) -> tuple[Path, CacheInfo] | None:
    """(folder, info) of the config's feature cache, checked against the model and sessions; None without one."""
    if not config.data.feature_cache:
        return None
    folder = Path(config.data.feature_cache)
    return folder, check_cache(folder, model, config, entries)


def stream_inputs(
    model: MMVAP, config: Config, shards_dir: Path, entries: list[IndexEntry], spec: WindowSpec
) -> dict[str, Any]:
    """:func:`window_inputs` with the config's feature cache, checked here (:func:`run_cache`)."""
    return window_inputs(model, shards_dir, entries, spec, run_cache(model, config, entries))


def window_inputs(
    model: MMVAP, shards_dir: Path, entries: list[IndexEntry], spec: WindowSpec,
    cache: tuple[Path, CacheInfo] | None,
) -> dict[str, Any]:
    """The :class:`~vapmodel.data.WindowStream` arguments that pick a run's windows: from the
    feature ``cache`` (a checked (folder, info) of :func:`run_cache`) if given, else from the
    shards (with the frontend's lead-in), and the model's loader-side features."""
    common = {"spec": replace(spec, lead_frames=lead_frames(model.backbone)), "features_fn": WindowFeatures(model)}
    if cache is None:
        return {"urls": session_shards(shards_dir, entries), **common}
    return {**cached_sessions(*cache, entries), **common}


def cached_sessions(folder: Path, info: CacheInfo, entries: list[IndexEntry]) -> dict[str, Any]:
    """How to read the sessions' cache shards (the ``urls``, ``decode`` and ``listing`` of
    :func:`vapmodel.data.decode_chunks`): their sizes and sample counts checked as they are read."""
    return {"urls": cached_urls(folder, info, entries), "decode": CachedSampleDecoder(info.dtype),
            "listing": cache_listing(folder, info, entries)}
