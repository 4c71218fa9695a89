"""`vapdata build`: sessions -> aligned, chunked, sharded WebDataset archives.

The package is split by concern: :mod:`~vapdata.build.config` (what a build is asked to
do, fingerprints), :mod:`~vapdata.build.media` (reading a session's streams),
:mod:`~vapdata.build.buffers` (bounded rolling buffers),
:mod:`~vapdata.build.session_build` (one session), :mod:`~vapdata.build.plan` (which
sessions to build) and :mod:`~vapdata.build.corpus` (worker processes, index, report).
The names below are the package's API.
"""

from __future__ import annotations

from vapdata.build.buffers import RollingBuffer
from vapdata.build.config import BuildConfig, input_fingerprint
from vapdata.build.corpus import BuildOutcome, build_corpus
from vapdata.build.media import MediaSources
from vapdata.build.plan import select_part
from vapdata.build.session_build import SessionBuildError, SessionResult, build_session

__all__ = [
    "BuildConfig",
    "BuildOutcome",
    "MediaSources",
    "RollingBuffer",
    "SessionBuildError",
    "SessionResult",
    "build_corpus",
    "build_session",
    "input_fingerprint",
    "select_part",
]
