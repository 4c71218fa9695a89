"""Command-line plumbing shared by the `vapdata` and `vapmodel` programs.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``. Modules are imported only when their command runs, so
``--help`` is instant and a command never pays for another's imports (torch, cv2).
User mistakes raise :class:`CommandError`, which is printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = _chosen_command(argv, commands)
    for command in commands:
        p = sub.add_parser(
            command.name,
            help=command.help,
            description=command.help,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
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
    try:
        return int(args._run(args) or 0)
    except CommandError as error:
        print(f"{prog} {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130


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
