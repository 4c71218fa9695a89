"""NoXi+J (sessions 085-150, Japanese and Chinese): the NoXi layouts, NoXi+J numbering."""

from __future__ import annotations

import os

from vapdata.corpora.noxi import discover_noxi
from vapdata.session import Session


def discover_noxij(root: str | os.PathLike) -> list[Session]:
    """All NoXi+J sessions under ``root`` (layouts A, B, C or a mix), sorted by id."""
    return discover_noxi(root, corpus="noxij")
