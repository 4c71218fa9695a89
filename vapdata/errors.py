"""The project's one family of errors, and the exit code of each kind.

Every error the toolkit raises on purpose derives from :class:`VapError`; both programs'
``main`` catch it once, print its message as one line and exit with its ``exit_code``:

- :class:`UsageError`, exit 2: the command line asks for something impossible;
- :class:`ConfigError`, exit 2: a setting (config file, ``--set``, flag) is wrong;
- :class:`InputError`, exit 2: a file or folder the user gave is missing or malformed;
- :class:`DiskFullError`, exit 3: the disk (or quota) filled up; free space and rerun;
- :class:`VapError` itself, exit 1: anything else the toolkit detected (failed sessions).

Exit 130 means interrupted (Ctrl-C); a traceback means a bug. Each area's error class
(``SplitError``, ``ShardFormatError``, ``RunError``...) subclasses one of these, and
most keep ``ValueError`` or ``RuntimeError`` as a second base so that older callers'
``except ValueError`` still hold. This module imports nothing: vapdata and vapmodel
(whose errors subclass these) both use it.
"""

from __future__ import annotations

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_DISK_FULL = 3
EXIT_INTERRUPTED = 130


class VapError(Exception):
    """A problem the toolkit detected; the message says what is wrong and how to fix it."""

    exit_code: int = EXIT_ERROR


class UsageError(VapError):
    """The command line asks for something impossible (a missing option, a clash)."""

    exit_code = EXIT_USAGE


class ConfigError(UsageError, ValueError):
    """A setting that does not fit its schema or range; the message names the file and key.

    ``key`` is the dotted setting at fault (``train.lr``; ``a/b`` for a check between
    settings), when there is one, so that the caller can say which file or ``--set`` gave
    it (:class:`vapdata.settings.Sources`).
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class InputError(VapError):
    """A file or folder the user gave is missing, unreadable or malformed; the message names it."""

    exit_code = EXIT_USAGE


class DiskFullError(VapError):
    """The disk or quota filled up; what was written so far is kept, rerun to finish."""

    exit_code = EXIT_DISK_FULL
