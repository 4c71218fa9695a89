"""Settings: dataclasses filled from a YAML file plus ``key=value`` overrides, every value checked.

Both programs configure themselves this one way: `vapmodel train`'s run config
(:mod:`vapmodel.config`) and `vapdata build`'s :class:`~vapdata.build.config.BuildConfig`.

- :func:`setting` declares a field with its allowed range or choices; :func:`check_settings`
  refuses a value outside it (and any NaN or infinite number).
- :func:`read_yaml` reads a file strictly: a syntax error, an empty file, a duplicate key or
  a file that is not a mapping is a :class:`~vapdata.errors.ConfigError` naming the file
  (and line), never a silent default.
- :func:`apply_override` applies ``--set section.key=value`` (the value parsed as YAML).
- :func:`build_settings` makes the dataclass from a mapping: unknown keys are refused with
  the known ones listed; values are coerced to the field's type hint (``3e-4`` -> float,
  ``a,b`` -> list).
- :class:`Sources` remembers where each value came from, so that an error names the file
  or the ``--set``/flag that gave the bad value.
- :func:`settings_yaml` prints settings as YAML that reads back to the same settings, and
  :func:`digest` is the fingerprint of a mapping.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from vapdata.errors import ConfigError
from vapdata.records import field_hints

T = TypeVar("T")


@dataclass(frozen=True)
class Range:
    """The values a setting may take: a numeric interval and/or a set of choices."""

    ge: float | None = None  # value >= ge
    gt: float | None = None  # value > gt
    le: float | None = None  # value <= le
    lt: float | None = None  # value < lt
    choices: tuple[Any, ...] = ()

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is out of range, or None when it fits."""
        if self.choices and value not in self.choices:
            return f"must be one of {', '.join(map(str, self.choices))}, got {value!r}"
        if not isinstance(value, int | float) or isinstance(value, bool):
            return None
        if not math.isfinite(value):
            return f"must be a finite number, got {value}"
        if (self.ge is not None and value < self.ge) or (self.gt is not None and value <= self.gt) or (
            self.le is not None and value > self.le
        ) or (self.lt is not None and value >= self.lt):
            return f"must be {self.describe()}, got {value}"
        return None

    def describe(self) -> str:
        """The range in words: ``>= 1``, ``in [0, 1)``, ``one of a, b``."""
        if self.choices:
            return f"one of {', '.join(map(str, self.choices))}"
        low = f"[{self.ge:g}" if self.ge is not None else f"({self.gt:g}" if self.gt is not None else ""
        high = f"{self.le:g}]" if self.le is not None else f"{self.lt:g})" if self.lt is not None else ""
        if low and high:
            return f"in {low}, {high}"
        bounds = ((self.ge, ">="), (self.gt, ">"), (self.le, "<="), (self.lt, "<"))
        return next((f"{op} {bound:g}" for bound, op in bounds if bound is not None), "any finite number")


def setting(default: Any, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
            lt: float | None = None, choices: typing.Iterable[Any] = ()) -> Any:  # fmt: skip
    """A dataclass field with its default and allowed values (for a list: of each item)."""
    return field(default=default, metadata={"range": Range(ge, gt, le, lt, tuple(choices))})


def setting_range(f: dataclasses.Field) -> Range | None:
    """The :class:`Range` a field was declared with (None: any value of its type)."""
    return f.metadata.get("range")


def iter_settings(instance: Any, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, Any]]:
    """(dotted key, field, value) of every leaf setting, nested sections flattened."""
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            yield from iter_settings(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f, value


def check_settings(instance: Any) -> None:
    """A :class:`ConfigError` naming the first setting outside its declared range."""
    for key, f, value in iter_settings(instance):
        limits = setting_range(f)
        if limits is None or value is None:
            continue
        for item in value if isinstance(value, list | tuple) else [value]:
            problem = limits.problem(item)
            if problem:
                raise ConfigError(f"{key} {problem}", key=key)


# --- reading ---------------------------------------------------------------------------


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML keeps the last)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first on line {seen[key] + 1})", key_node.start_mark
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping in a settings file; any fault is a ConfigError naming the file (and line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read it ({error})") from None
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(error, "problem", None) or str(error)
        raise ConfigError(f"{where}: not valid YAML: {problem}") from None
    if data is None:
        raise ConfigError(f"{path} is empty: write the settings to change (see --print-config), or drop --config")
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping of settings, got {type(data).__name__}")
    return data


def apply_override(data: dict[str, Any], override: str) -> str:
    """Set ``section.key=value`` in a settings mapping (the value parsed as YAML: 1e-4, [en,fr],
    true); returns the dotted key."""
    key, sep, text = override.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {override!r} must look like section.key=value (or key=value), e.g. train.lr=3e-4")
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError:
        value = text  # a plain string such as a path with a colon
    return set_value(data, key.strip(), value, f"--set {override}")


def set_value(data: dict[str, Any], key: str, value: Any, given_as: str) -> str:
    """Set the dotted ``key`` in a nested mapping, creating sections; returns ``key``."""
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{given_as}: {part!r} is not a section", key=key)
    node[parts[-1]] = value
    return key


class Sources:
    """Where the values of one configuration came from: a file and the overrides after it."""

    def __init__(self, file: str | Path | None = None) -> None:
        self.file = str(file) if file is not None else None
        self.given: dict[str, str] = {}  # dotted key -> how it was given (--set k=v, --flag v)

    def override(self, data: dict[str, Any], text: str) -> None:
        """Apply one ``--set key=value``."""
        self.given[apply_override(data, text)] = f"--set {text}"

    def flag(self, data: dict[str, Any], key: str, value: Any, given_as: str) -> None:
        """Apply a command-line flag that is a shorthand of setting ``key``."""
        self.given[set_value(data, key, value, given_as)] = given_as

    def name(self, key: str | None) -> str | None:
        """What gave ``key`` (or the last given of ``a/b``, keys checked together) its value:
        the override or flag, else the file; None for the defaults."""
        keys = key.split("/") if key else []
        for given, how in reversed(self.given.items()):
            if any(k == given or k.startswith(given + ".") or given.startswith(k + ".") for k in keys):
                return how
        return self.file

    def build(self, make: Callable[[], T]) -> T:
        """``make()``, its ConfigError prefixed with the source of the bad key."""
        try:
            return make()
        except ConfigError as error:
            source = self.name(error.key)
            raise ConfigError(f"{source}: {error}" if source else str(error), key=error.key) from None


# --- building ---------------------------------------------------------------------------


def build_settings(cls: type[T], data: Any, where: str = "") -> T:
    """Dataclass ``cls`` from a mapping of its fields (missing ones keep their defaults)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where.rstrip('.') or 'settings'} must be a mapping, got {data!r}",
                          key=where.rstrip(".") or None)  # fmt: skip
    hints = field_hints(cls)
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(where + str(k) for k in unknown)}; known: {', '.join(where + k for k in hints)}",
            key=where + str(unknown[0]),
        )
    values = {name: _coerce(data[name], hints[name], f"{where}{name}") for name in data}
    return cls(**values)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """``value`` as type ``hint``: int -> float, ``3e-4`` strings -> float, ``a,b`` -> list."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), key)
    if dataclasses.is_dataclass(hint):
        return build_settings(hint, value, f"{key}.")
    container = origin or hint
    if container in (list, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {value!r}", key=key)
        return container(_coerce(item, args[0], f"{key}[{i}]") for i, item in enumerate(value)) if args else container(value)
    if container is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping, got {value!r}", key=key)
        return dict(value)
    return _scalar(value, hint, key)


def _scalar(value: Any, hint: Any, key: str) -> Any:
    if hint is Any:
        return value
    if hint is float:
        try:
            if isinstance(value, bool):
                raise TypeError
            return float(value)  # YAML 1.1 reads 3e-4 as a string
        except (TypeError, ValueError):
            raise ConfigError(f"{key} must be a number, got {value!r}", key=key.split("[")[0]) from None
    if hint in (bool, int, str) and (not isinstance(value, hint) or (hint is int and isinstance(value, bool))):
        kind = "true or false" if hint is bool else hint.__name__
        raise ConfigError(f"{key} must be {kind}, got {value!r}", key=key.split("[")[0])
    return value


# --- writing ----------------------------------------------------------------------------


def plain(value: Any) -> Any:
    """Settings as plain data: dataclasses as dicts, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value


def settings_yaml(settings: Any) -> str:
    """YAML of settings (a dataclass or mapping), in field order, that reads back to them."""
    return yaml.safe_dump(plain(settings), sort_keys=False, allow_unicode=True)


def digest(value: Any) -> str:
    """Fingerprint of plain data: 16 hex digits of the sha256 of its sorted JSON."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]
