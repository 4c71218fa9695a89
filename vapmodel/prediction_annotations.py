"""A session's predictions as annotation files for NOVA, ELAN and Praat (`vapmodel predict --annotations`).

From one :class:`~vapmodel.predict.PredictionTable` and the moments report of
:func:`~vapmodel.predicted_events.moments_report` (exactly the moments ``--events`` lists):

- **NOVA** (``<scheme>.<role>.mmvap.annotation`` + ``~``, the names NOVA gives its own files):
  continuous schemes ``p_now``, ``p_future`` and ``va`` per speaker at the table's frame rate
  (25 Hz, scores in [0, 1]), and one discrete scheme per family of moments: ``shift_hold``
  (shift, hold), ``pred_shift``, ``pred_backchannel`` and ``short_long`` (short, long), each
  moment under the role of the speaker it is about. A discrete row's confidence is the
  probability the model gave its label (the moment's score; 1 − score for hold and short).
- **ELAN** (``<session>.eaf``) and **Praat** (``<session>.TextGrid``): a tier per moment type
  and speaker (``"<role> <type>"``) plus a ``"<role> VA"`` tier of the stretches where the
  moment rules take the speaker as speaking (VA with the rules' hysteresis).

Roles are the session's (expert/novice for NoXi, a manifest's own) when they make file
names, else ``a``/``b``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vapdata.annotations.nova import (
    Annotation,
    Label,
    SchemeType,
    Score,
    annotation_filename,
    write_annotation,
)
from vapdata.annotations.tiers import Interval, Tier, write_eaf, write_textgrid
from vapdata.constants import SPEAKER_KEYS
from vapdata.events import find_islands
from vapmodel.predict import PredictionTable
from vapmodel.predicted_events import RULES, MomentRules, MomentTracker

ANNOTATOR = "mmvap"
CONTINUOUS_SCHEMES = ("p_now", "p_future", "va")
MOMENT_SCHEMES = {  # NOVA discrete scheme -> its labels (ids are the positions)
    "shift_hold": ("shift", "hold"),
    "pred_shift": ("pred_shift",),
    "pred_backchannel": ("pred_backchannel",),
    "short_long": ("short", "long"),
}
NEGATIVE_LABELS = ("hold", "short")  # a low score decided these: their confidence is 1 − score
VA_TIER = "VA"
_ROLE = re.compile(r"[A-Za-z0-9_-]+")


def annotation_roles(roles: Sequence[str] | None) -> tuple[str, str]:
    """The session's two roles if they are distinct file-name-safe names, else ``a``, ``b``."""
    roles = tuple(roles or ())
    if len(roles) == 2 and roles[0] != roles[1] and all(_ROLE.fullmatch(str(r)) for r in roles):
        return str(roles[0]), str(roles[1])
    return SPEAKER_KEYS


def write_prediction_annotations(
    out_dir: Path, table: PredictionTable, report: dict[str, Any], session: str,
    roles: Sequence[str] | None = None, media: Sequence[Path] = (),
) -> list[Path]:  # fmt: skip
    """NOVA, ELAN and Praat files of one session's predictions in ``out_dir``; the paths written.

    ``media`` (the recording's audio and video) is linked from the ELAN file.
    """
    out_dir = Path(out_dir)
    roles = annotation_roles(roles)
    moments = report["events"]
    paths = [write_annotation(out_dir / annotation_filename(a.scheme, a.role, ANNOTATOR), a)
             for a in nova_annotations(table, moments, roles)]  # fmt: skip
    tiers = moment_tiers(table, report, roles)
    stem = session.replace("/", "-")
    paths.append(write_eaf(out_dir / f"{stem}.eaf", tiers, media))
    paths.append(write_textgrid(out_dir / f"{stem}.TextGrid", tiers, len(table) / table.frame_hz))
    return paths


def nova_annotations(table: PredictionTable, moments: list[dict], roles: tuple[str, str]) -> list[Annotation]:
    """Continuous p_now / p_future / va and discrete moment schemes, per speaker."""
    annotations = []
    for speaker, role in enumerate(roles):
        for name in CONTINUOUS_SCHEMES:
            values = getattr(table, name)[:, speaker]
            annotations.append(Annotation(
                scheme=name, type=SchemeType.CONTINUOUS, rows=[Score(float(v), 1.0) for v in values],
                sr=float(table.frame_hz), min_score=0.0, max_score=1.0, role=role, annotator=ANNOTATOR,
            ))  # fmt: skip
        mine = [m for m in moments if m["speaker"] == SPEAKER_KEYS[speaker]]
        for scheme, labels in MOMENT_SCHEMES.items():
            rows = [Label(m["start_s"], m["end_s"], labels.index(m["type"]), _confidence(m))
                    for m in mine if m["type"] in labels]  # fmt: skip
            annotations.append(Annotation(
                scheme=scheme, type=SchemeType.DISCRETE, rows=sorted(rows), items=dict(enumerate(labels)),
                role=role, annotator=ANNOTATOR,
            ))  # fmt: skip
    return annotations


def _confidence(moment: dict) -> float:
    score = float(moment["score"])
    return round(1.0 - score, 6) if moment["type"] in NEGATIVE_LABELS else score


def moment_tiers(table: PredictionTable, report: dict[str, Any], roles: tuple[str, str]) -> list[Tier]:
    """Per speaker: a VA tier, then a tier per moment type (in :data:`RULES` order)."""
    speaking = speaking_frames(table, report)
    tiers = []
    for speaker, role in enumerate(roles):
        islands = find_islands(speaking[:, speaker])
        va = [Interval(s / table.frame_hz, (s + n) / table.frame_hz, VA_TIER)
              for s, n, on in zip(islands.start, islands.length, islands.value) if on]  # fmt: skip
        tiers.append(Tier(f"{role} {VA_TIER}", va))
        for kind in RULES:
            intervals = [Interval(m["start_s"], m["end_s"], kind) for m in report["events"]
                         if m["type"] == kind and m["speaker"] == SPEAKER_KEYS[speaker]]  # fmt: skip
            tiers.append(Tier(f"{role} {kind}", intervals))
    return tiers


def speaking_frames(table: PredictionTable, report: dict[str, Any]) -> np.ndarray:
    """(N, 2) bool: who the moment rules of ``report`` take as speaking at each frame."""
    tracker = MomentTracker(report["thresholds"], table.frame_hz, MomentRules(**report["settings"]))
    speaking = np.zeros((len(table), 2), bool)
    for t in range(len(table)):
        tracker.step(table.p_now[t], table.p_future[t], table.va[t])
        speaking[t] = tracker.active
    return speaking
