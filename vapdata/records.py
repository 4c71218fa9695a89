"""Typed, versioned JSON records: what the build and the runs write, read back strictly.

A record is a dataclass that also derives from :class:`Record` (a plain mixin, so frozen
and mutable dataclasses can both use it). ``to_dict()`` gives its JSON object, nested
records as objects; ``from_dict(data, where)`` reads one back:

- the format version (the field named by ``VERSION_KEY``) must be one of ``READABLE``;
  a file of an older version goes through :meth:`Record.upgrade`, the one place where
  an older format's missing fields get the values that format implies;
- every field must be present (a current-format file that lacks one is an error naming
  the file), except those listed in ``OPTIONAL`` (which ``to_dict`` leaves out while None);
- every value must have its field's type (``int``, ``float``, ``str``, ``bool``, lists,
  dicts, ``X | None`` and nested records are checked; other hints are taken as they are);
- unknown keys are an error, unless the record names an ``EXTRA`` field that keeps them
  (written back as they were, for fields written by newer tools);
- the dataclass's own ``__post_init__`` validation runs, and its ValueError is reported
  as a :class:`RecordError` naming the file.

Example::

    @dataclass(frozen=True)
    class Thing(Record):
        VERSION_KEY: ClassVar[str] = "format_version"
        VERSION: ClassVar[int] = 2
        READABLE: ClassVar[tuple[int, ...]] = (1, 2)

        name: str
        size: int = 0
        format_version: int = 2

        @classmethod
        def upgrade(cls, data: dict, version: int, where: str) -> dict:
            return {"size": 0, **data}  # format 1 had no size

    thing = Thing.from_dict(json.loads(path.read_text()), where=str(path))
    atomic_write_bytes(path, json.dumps(thing.to_dict()).encode())
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from vapdata.errors import InputError

R = TypeVar("R", bound="Record")


class RecordError(InputError, ValueError):
    """A JSON file that is not the record it should be; the message names the file and the fault."""


class Record:
    """Mixin of a dataclass that is written as JSON and read back with checks (see module doc)."""

    VERSION_KEY: ClassVar[str | None] = None  # the field that holds the format version
    VERSION: ClassVar[int] = 1  # the version this tool writes
    READABLE: ClassVar[tuple[int, ...]] = ()  # versions read (default: VERSION only)
    MISSING_VERSION: ClassVar[int | None] = None  # version of a file without the key (None: error)
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()  # fields a file may omit (None: not written)
    EXTRA: ClassVar[str | None] = None  # dict field keeping unknown keys (None: they are errors)
    UPGRADE_HINT: ClassVar[str] = "rebuild it or upgrade the tool"

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of this record (nested records as objects; ``EXTRA`` merged in)."""
        record = {
            f.name: plain(getattr(self, f.name))
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if not (f.name in self.OPTIONAL and getattr(self, f.name) is None)
        }
        if self.EXTRA is not None:
            extra = record.pop(self.EXTRA)
            record.update({k: v for k, v in extra.items() if k not in record})
        return record

    @classmethod
    def from_dict(cls: type[R], data: Any, where: str) -> R:
        """The record of a JSON object read from ``where`` (a file name, for messages)."""
        if not isinstance(data, dict):
            raise RecordError(f"{where}: expected a JSON object, got {type(data).__name__}")
        data = cls._upgraded(data, where)
        hints = field_hints(cls)
        known = set(hints) - ({cls.EXTRA} if cls.EXTRA else set())
        missing = sorted(known - set(data) - cls.OPTIONAL)
        if missing:
            raise RecordError(f"{where}: missing {', '.join(missing)}; {cls.UPGRADE_HINT}")
        unknown = sorted(set(data) - known)
        if unknown and cls.EXTRA is None:
            raise RecordError(f"{where}: unknown fields {', '.join(unknown)}")
        values = {name: _value(hints[name], data[name], f"{where}: {name}") for name in known if name in data}
        if cls.EXTRA is not None:
            values[cls.EXTRA] = {k: data[k] for k in unknown}
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:
            raise RecordError(f"{where}: {error}") from None

    @classmethod
    def read(cls: type[R], path: str | os.PathLike) -> R:
        """The record in a JSON file; a missing or malformed file is a RecordError naming it."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RecordError(f"{path}: not found") from None
        except OSError as error:
            raise RecordError(f"{path}: cannot be read ({error.strerror or error})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise RecordError(f"{path}: not JSON ({error})") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def upgrade(cls, data: dict[str, Any], version: int, where: str) -> dict[str, Any]:
        """``data`` of an older readable ``version`` in the current shape (override per record)."""
        return data

    @classmethod
    def _upgraded(cls, data: dict[str, Any], where: str) -> dict[str, Any]:
        key = cls.VERSION_KEY
        if key is None:
            return data
        if key not in data and cls.MISSING_VERSION is not None:
            data = {**data, key: cls.MISSING_VERSION}
        version = data.get(key)
        readable = cls.READABLE or (cls.VERSION,)
        if key not in data:
            raise RecordError(f"{where}: missing {key}; {cls.UPGRADE_HINT}")
        if version not in readable:
            raise RecordError(
                f"{where}: {key} {version}; this tool reads {', '.join(map(str, readable))}: "
                f"{cls.UPGRADE_HINT}"
            )
        return data if version == cls.VERSION else cls.upgrade(dict(data), version, where)


def plain(value: Any) -> Any:
    """A value as JSON data: records as their dicts, tuples as lists, containers recursively."""
    if isinstance(value, Record):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value


@functools.cache
def field_hints(cls: type) -> dict[str, Any]:
    """The resolved type hint of each field of dataclass ``cls``, in field order (cached: do
    not change the dict)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


_SCALARS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _value(hint: Any, value: Any, where: str) -> Any:
    """``value`` checked against the type ``hint`` (nested records built)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _value(options[0], value, where)
        return value
    if isinstance(hint, type) and issubclass(hint, Record):
        return hint.from_dict(value, where)
    if hint in _SCALARS:
        if not _is_scalar(hint, value):
            raise RecordError(f"{where} must be {_SCALARS[hint]}, got {json.dumps(value)}")
        return value
    container = origin or hint
    if container in (list, tuple, dict) and not isinstance(value, list if container is tuple else container):
        raise RecordError(f"{where} must be a JSON {'object' if container is dict else 'list'}, got {json.dumps(value)}")
    if container is list and args:
        return [_value(args[0], item, f"{where}[{i}]") for i, item in enumerate(value)]
    if container is tuple and args:
        return tuple(_value(args[0], item, f"{where}[{i}]") for i, item in enumerate(value))
    if container is dict and len(args) == 2:
        return {k: _value(args[1], item, f"{where}.{k}") for k, item in value.items()}
    return value


def _is_scalar(hint: type, value: Any) -> bool:
    if isinstance(value, bool):
        return hint is bool
    if hint is float:
        return isinstance(value, int | float)
    return isinstance(value, hint)
