"""Command-line plumbing shared by the `vapdata` and `vapmodel` programs.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``. Modules are imported only when their command runs, so
``--help`` is instant and a command never pays for another's imports (torch, cv2).
User mistakes raise :class:`CommandError`, which is printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path


class CommandError(Exception):
    """A problem the user can fix; the message says what is wrong and how to fix it."""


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
    """Parse ``argv``, run the chosen command, turn user errors into one-line messages."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog, description, commands, argv)
    args = parser.parse_args(argv)
    configure_logging(prog, args.verbose, args.quiet)
    try:
        return int(args._run(args) or 0)
    except CommandError as error:
        print(f"{prog} {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130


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
