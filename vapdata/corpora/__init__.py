"""Corpus adapters: find the sessions of a corpus on disk and describe them as Sessions.

``discover(corpus, root, manifest=None)`` is the one entry point; ``scan`` (in
:mod:`vapdata.corpora.scan`) inventories what was found. Corpora: ``noxi`` and
``noxij`` (layouts A/B/C, auto-detected, mixed allowed), ``edr`` and ``dyadic`` (a user
manifest). Nothing downstream reads a corpus folder: it reads these Sessions.
"""

from __future__ import annotations

import os
from pathlib import Path

from vapdata.corpora.manifest import ManifestError, find_manifest, read_manifest
from vapdata.corpora.noxi import discover_noxi
from vapdata.corpora.noxij import discover_noxij
from vapdata.session import Session

CORPORA = ("noxi", "noxij", "edr", "dyadic")
MANIFEST_CORPORA = ("edr", "dyadic")


def discover(
    corpus: str, root: str | os.PathLike, manifest: str | os.PathLike | None = None
) -> list[Session]:
    """Sessions of ``corpus`` under ``root``, sorted by id; missing files are normal.

    A ``manifest`` overrides folder discovery for any corpus; ``edr`` and ``dyadic``
    need one (given, or a ``manifest.csv|yaml|json`` in ``root``).
    """
    if corpus not in CORPORA:
        raise ValueError(f"unknown corpus {corpus!r}; choose one of {', '.join(CORPORA)}")
    root = Path(root)
    if manifest is None and corpus in MANIFEST_CORPORA:
        manifest = find_manifest(root)
        if manifest is None:
            raise ManifestError(
                f"corpus {corpus!r} has no public layout: give --manifest FILE or put a "
                f"manifest.csv/yaml/json in {root} (see docs/corpora.md)"
            )
    if manifest is not None:
        return read_manifest(manifest, corpus=corpus, root=root)
    return discover_noxij(root) if corpus == "noxij" else discover_noxi(root)


__all__ = ["CORPORA", "ManifestError", "discover"]
