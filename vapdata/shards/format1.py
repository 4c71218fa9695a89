"""Format 1: what shards built before format 2 lack, and the values their build implies.

The one place where older records are upgraded: the index entries, the samples'
``meta.json`` and ``build_config.json`` of a format-1 build all go through here (their
records' ``upgrade`` hooks), so no reader keeps its own defaults. Format 1 had no
``boxes.npy`` (a format-1 chunk decodes with ``boxes = None``), no crop preset (crops
were cut with the former ``head`` framing), no ``face_lookahead`` (the offline face
pipeline looked up to 18 frames ahead) and recorded each speaker's A/V offset as a bare
number (``av_offsets_s``), without the reliability checks of format 2.
"""

from __future__ import annotations

from typing import Any

from vapdata.faces.crop import FORMER_CROP, crop_description

FORMAT1_FACE_LOOKAHEAD = 18  # the former offline face pipeline's look-ahead, in frames
UNCHECKED_OFFSET = "format 1 recorded the offset without reliability checks"


def upgrade_build_config(config: dict[str, Any]) -> dict[str, Any]:
    """The ``config`` object of a format-1 ``build_config.json`` with the format-2 settings."""
    return {"crop": FORMER_CROP, "face_lookahead": FORMAT1_FACE_LOOKAHEAD, **config}


def upgrade_index_entry(record: dict[str, Any]) -> dict[str, Any]:
    """A format-1 index entry with the fields format 2 added."""
    return _offsets({"crop": FORMER_CROP, "face_lookahead": FORMAT1_FACE_LOOKAHEAD, **record})


def upgrade_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """A format-1 ``meta.json`` with the fields format 2 added."""
    detector = meta.get("detector") or {}
    crop = crop_description(FORMER_CROP, detector.get("name", ""))
    return _offsets({"crop": crop, "face_lookahead": FORMAT1_FACE_LOOKAHEAD, **meta})


def _offsets(record: dict[str, Any]) -> dict[str, Any]:
    """``av_offsets_s`` (bare seconds) as format 2's ``av_offsets`` records, marked unreliable."""
    if "av_offsets" in record or "av_offsets_s" not in record:
        return record
    seconds = record.pop("av_offsets_s")
    record["av_offsets"] = [
        {"offset_s": s, "peak": None, "frames": None, "reliable": False, "reason": UNCHECKED_OFFSET}
        for s in seconds
    ]
    return record
