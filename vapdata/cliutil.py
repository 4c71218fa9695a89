"""Command-line plumbing shared by the `vapdata` and `vapmodel` programs.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``. Modules are imported only when their command runs, so
``--help`` is instant and a command never pays for another's imports (torch, cv2).
Every error of the project's family (:mod:`vapdata.errors`) is caught once, in
:func:`run_cli`, and printed as one line with its kind's exit code, never a traceback;
a command raises :class:`CommandError` for a command-line mistake of its own.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vapdata.errors import EXIT_INTERRUPTED, UsageError, VapError


class CommandError(UsageError):
    """A command-line problem the user can fix; the message says what is wrong and how to fix it."""


@dataclass(frozen=True)
class Command:
    """One subcommand: its name, the module implementing it, and its one-line help."""

    name: str
    module: str
    help: str


def _chosen_command(argv: Sequence[str], commands: Sequence[Command]) -> str | None:
    names = {c.name for c in commands}
    return next((a for a in argv if a in names), None)


def build_parser(
    prog: str, description: str, commands: Sequence[Command], argv: Sequence[str]
) -> argparse.ArgumentParser:
    """Parser with every subcommand listed, and full arguments for the one being run."""
    from vapdata import __version__

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_verbosity_arguments(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = _chosen_command(argv, commands)
    for command in commands:
        p = sub.add_parser(
            command.name,
            help=command.help,
            description=command.help,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        add_verbosity_arguments(p, default=argparse.SUPPRESS)  # also accepted after the command
        if command.name == chosen:
            module = importlib.import_module(command.module)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def run_cli(
    prog: str, description: str, commands: Sequence[Command], argv: Sequence[str] | None = None
) -> int:
    """Parse ``argv``, run the chosen command, turn the project's errors into one-line
    messages and their kind's exit code (:mod:`vapdata.errors`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog, description, commands, argv)
    args = parser.parse_args(argv)
    configure_logging(prog, args.verbose, args.quiet)
    try:
        return int(args._run(args) or 0)
    except VapError as error:
        print(f"{prog} {args.command}: error: {error_message(error)}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def error_message(error: VapError) -> str:
    """The error's own one-line message.

    An error raised in a data-loader worker process reaches the main process with the
    worker's traceback in front of its message ("Caught X in DataLoader worker process
    0. Original Traceback ... X: message"); the message is its last line's.
    """
    text = str(error)
    if "\nOriginal Traceback" not in text:
        return text
    last = text.rstrip().splitlines()[-1]
    return last.split(": ", 1)[1] if ": " in last else last


def add_settings_arguments(parser: argparse.ArgumentParser, config_help: str, example: str) -> None:
    """``--config FILE``, ``--set KEY=VALUE`` and ``--print-config``: the one way both
    programs take settings (read and checked by :mod:`vapdata.settings`)."""
    parser.add_argument("--config", default=None, help=config_help)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a setting of --config, e.g. --set {example} (repeatable; "
                        "the value is read as YAML)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the effective settings as YAML and stop, creating nothing "
                        "(the output, given back with --config, means the same settings)")


def printed_config(args: argparse.Namespace, config: object) -> bool:
    """With --print-config: the settings printed as YAML (True: stop, nothing created)."""
    if args.print_config:
        from vapdata.settings import settings_yaml

        print(settings_yaml(config), end="")
    return args.print_config


def add_verbosity_arguments(parser: argparse.ArgumentParser, default: object = None) -> None:
    """``-v/--verbose`` (debug messages too) and ``-q/--quiet`` (errors only)."""
    parser.add_argument("-v", "--verbose", action="count", default=0 if default is None else default,
                        help="more messages (debug details)")
    parser.add_argument("-q", "--quiet", action="store_true", default=False if default is None else default,
                        help="errors only, no notes or warnings (progress bars stay; --no-progress hides them)")


def configure_logging(prog: str, verbose: int = 0, quiet: bool = False) -> None:
    """Messages of the library's loggers to stderr as ``prog: level: message``: info by
    default, debug with ``-v``, errors only with ``-q``."""
    level = logging.ERROR if quiet else logging.DEBUG if verbose else logging.INFO
    handler = _CliHandler()
    handler.setFormatter(logging.Formatter(f"{prog}: %(levelname)s: %(message)s"))
    for name in ("vapdata", "vapmodel"):
        logger = logging.getLogger(name)
        logger.handlers = [h for h in logger.handlers if not isinstance(h, _CliHandler)] + [handler]
        logger.setLevel(level)


class _CliHandler(logging.StreamHandler):
    """The handler :func:`configure_logging` installs (replaced, not stacked, on a rerun).

    It writes to the ``sys.stderr`` of the moment, so a caller that swaps stderr (tests,
    progress-bar wrappers) still gets the messages.
    """

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


# --- argument types: validate at parse time so errors name the flag -----------------


def _bounded_number(text: str, parse: type, minimum: float, strict: bool) -> float:
    """Parse ``text`` with ``parse`` (int or float) and check it is >= (or >) ``minimum``."""
    try:
        value = parse(text)
    except ValueError:
        kind = "a whole number" if parse is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if value < minimum or (strict and value == minimum):
        bound = f"> {minimum}" if strict else f">= {minimum}"
        raise argparse.ArgumentTypeError(f"expected a number {bound}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _bounded_number(text, int, 1, strict=False)


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _bounded_number(text, int, 0, strict=False)


def positive_float(text: str) -> float:
    """argparse type: a number > 0."""
    return _bounded_number(text, float, 0, strict=True)


def existing_dir(text: str) -> Path:
    """argparse type: a directory that exists."""
    path = Path(text).expanduser()
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"directory {text!r} does not exist")
    return path


def existing_file(text: str) -> Path:
    """argparse type: a file that exists."""
    path = Path(text).expanduser()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"file {text!r} does not exist")
    return path


def comma_list(text: str) -> list[str]:
    """argparse type: ``a,b,c`` -> ["a", "b", "c"] (empty items dropped)."""
    return [item.strip() for item in text.split(",") if item.strip()]


# --- output paths: checked before the work starts, so a bad one costs nothing ------------


def check_outputs(
    files: dict[str, Path | None] | None = None, dirs: dict[str, Path | None] | None = None,
    inputs: Sequence[Path] = (),
) -> None:
    """A one-line CommandError naming the flag unless every output can be written.

    ``files`` and ``dirs`` map a flag to the file or folder it names (None: not given).
    A file must not be a folder and a folder not a file; nothing may lie under a file;
    the nearest existing folder must take a new file (tried, so it also holds for root on
    a read-only mount); no two outputs may be one path, and no output an input.
    """
    files = {flag: Path(p) for flag, p in (files or {}).items() if p is not None}
    dirs = {flag: Path(p) for flag, p in (dirs or {}).items() if p is not None}
    for flag, path in files.items():
        if path.is_dir():
            raise CommandError(f"{flag} {path} is a folder: give the file to write")
    for flag, path in dirs.items():
        if path.exists() and not path.is_dir():
            raise CommandError(f"{flag} {path} is a file, not a folder: choose another {flag}")
    seen: dict[Path, str] = {Path(p).resolve(): "an input" for p in inputs}
    for flag, path in {**files, **dirs}.items():
        resolved = path.resolve()
        if resolved in seen:
            other = seen[resolved]
            raise CommandError(f"{flag} {path} is {other if other == 'an input' else 'also ' + other}: "
                               "give each output its own path")  # fmt: skip
        seen[resolved] = flag
        _check_writable(flag, path, is_dir=flag in dirs)


def _check_writable(flag: str, path: Path, is_dir: bool) -> None:
    """The folder that will hold ``path`` (its nearest existing one) takes a new file."""
    import tempfile

    existing = path if is_dir and path.is_dir() else path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise CommandError(f"{flag} {path}: {existing} is a file, so nothing can be created under it")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        raise CommandError(f"{flag} {path}: cannot write in {existing} ({error.strerror}); "
                           f"choose a writable {flag}") from None  # fmt: skip
