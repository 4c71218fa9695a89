"""NOVA annotations: the ``.annotation`` XML header plus its ``.annotation~`` data file.

Own implementation of the format as docs/corpora.md ("NOVA annotation files") describes it
(the official readers are GPL or unmaintained). Supported: DISCRETE, FREE and CONTINUOUS schemes, the
ASCII and BINARY data encodings, GARBAGE labels (id -1), NaN scores, text written in
UTF-8 or Windows ANSI (cp1252), and the binary FREE length defect of NOVA's writer (it
stores a label's character count but writes its UTF-8 bytes): such files are recovered
with a warning, or rejected with the byte offset where they stop making sense.

File names follow NOVA: ``<scheme>.<role>.<annotator>.annotation`` (+ ``~``).
"""

from __future__ import annotations

import math
import os
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vapdata.annotations.validate import (
    MAX_PLAUSIBLE_TIME_S,
    AnnotationFormatError,
    check_span,
)
from vapdata.fsutil import atomic_write_many, decode_text

GARBAGE = -1  # NOVA's id for "garbage" segments in discrete schemes
DATA_SUFFIX = "~"
ANNOTATION_SUFFIX = ".annotation"
SSI_VERSION = "3"

_DISCRETE_BINARY = np.dtype([("from", "<f8"), ("to", "<f8"), ("id", "<i4"), ("conf", "<f4")])
_CONTINUOUS_BINARY = np.dtype([("score", "<f4"), ("conf", "<f4")])
_FREE_HEADER = struct.Struct("<ddI")
_FLOAT32 = struct.Struct("<f")
_NAN_SPELLING = re.compile(r"[+-]?(?:nan\(\w*\)|1\.#(?:qnan|snan|ind)0*)", re.IGNORECASE)
_INF_SPELLING = re.compile(r"[+-]?(?:1\.#inf0*|∞)", re.IGNORECASE)


class NovaFormatError(AnnotationFormatError):
    """A NOVA file that cannot be read; the message names the file and the problem."""


class SchemeType(StrEnum):
    """The three NOVA scheme types."""

    DISCRETE = "DISCRETE"
    FREE = "FREE"
    CONTINUOUS = "CONTINUOUS"


class Label(NamedTuple):
    """One DISCRETE (``label`` = int id) or FREE (``label`` = text) segment, in seconds."""

    start: float
    end: float
    label: int | str
    conf: float = 1.0


class Score(NamedTuple):
    """One CONTINUOUS sample; sample ``i`` is at time ``i / sr``."""

    score: float
    conf: float = 1.0


@dataclass
class Annotation:
    """One NOVA annotation: its scheme, who made it, and its rows.

    ``rows`` holds :class:`Label` for DISCRETE/FREE and :class:`Score` for CONTINUOUS.
    ``items`` maps discrete ids to names (ids need not be contiguous). ``warnings``
    lists what the reader had to repair (e.g. the binary FREE length defect).
    """

    scheme: str
    type: SchemeType
    rows: list = field(default_factory=list)
    items: dict[int, str] = field(default_factory=dict)
    sr: float | None = None
    min_score: float | None = None
    max_score: float | None = None
    role: str | None = None
    annotator: str | None = None
    meta: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.type = SchemeType(str(getattr(self.type, "value", self.type)).upper())
        if self.type is SchemeType.CONTINUOUS:
            self.rows = [Score(*r) for r in self.rows]
            if not self.sr or self.sr <= 0:
                raise ValueError(f"continuous scheme {self.scheme!r} needs a positive sr")
        else:
            self.rows = [Label(*r) for r in self.rows]

    def label_name(self, label: int | str) -> str:
        """Name of a row's label: the item name for discrete ids, the text for free."""
        if self.type is SchemeType.FREE:
            return str(label)
        if label == GARBAGE:
            return "GARBAGE"
        return self.items.get(int(label), str(label))

    def segments(self, labels: Iterable[int | str] | None = None) -> list[tuple[float, float]]:
        """(start, end) of the labelled rows, sorted; GARBAGE and empty free labels left out.

        ``labels`` keeps only rows whose id or name is listed (e.g. ``["VOICE"]``).
        """
        if self.type is SchemeType.CONTINUOUS:
            raise ValueError(f"scheme {self.scheme!r} is continuous: it has no segments")
        wanted = None if labels is None else {str(x) for x in labels}
        out = []
        for row in self.rows:
            if self.type is SchemeType.DISCRETE and row.label == GARBAGE:
                continue
            if self.type is SchemeType.FREE and not str(row.label).strip():
                continue
            name = self.label_name(row.label)
            if wanted is not None and name not in wanted and str(row.label) not in wanted:
                continue
            out.append((float(row.start), float(row.end)))
        return sorted(out)

    def scores(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous scores and confidences as float32 arrays (NaN kept)."""
        if self.type is not SchemeType.CONTINUOUS:
            raise ValueError(f"scheme {self.scheme!r} is {self.type.value}, not continuous")
        values = np.array([r.score for r in self.rows], dtype=np.float32)
        confs = np.array([r.conf for r in self.rows], dtype=np.float32)
        return values, confs


# --- names -------------------------------------------------------------------------


def annotation_filename(scheme: str, role: str, annotator: str) -> str:
    """NOVA's file name for an annotation: ``<scheme>.<role>.<annotator>.annotation``."""
    return f"{scheme}.{role}.{annotator}{ANNOTATION_SUFFIX}"


def parse_annotation_filename(path: str | os.PathLike) -> tuple[str, str | None, str | None]:
    """(scheme, role, annotator) from a NOVA annotation file name; missing parts are None."""
    name = Path(path).name
    if name.endswith(DATA_SUFFIX):
        name = name[: -len(DATA_SUFFIX)]
    if name.endswith(ANNOTATION_SUFFIX):
        name = name[: -len(ANNOTATION_SUFFIX)]
    parts = name.split(".")
    if len(parts) >= 3:
        return ".".join(parts[:-2]), parts[-2], parts[-1]
    if len(parts) == 2:
        return parts[0], parts[1], None
    return parts[0], None, None


def data_path(path: str | os.PathLike) -> Path:
    """The ``.annotation~`` data file that belongs to a ``.annotation`` header."""
    return Path(f"{os.fspath(path)}{DATA_SUFFIX}")


# --- reading -----------------------------------------------------------------------


def read_annotation(path: str | os.PathLike) -> Annotation:
    """Read a NOVA ``.annotation`` header and its ``.annotation~`` data file."""
    path = Path(path)
    if path.name.endswith(DATA_SUFFIX):
        path = path.with_name(path.name[: -len(DATA_SUFFIX)])
    header = _read_header(path)
    data_file = _existing_data_file(path)
    data = data_file.read_bytes()
    annotation = header["annotation"]
    if header["binary"]:
        annotation.rows = _parse_binary(data, annotation, header["size"], data_file)
    else:
        annotation.rows = _parse_ascii(decode_text(data)[0], annotation.type, data_file)
    size = header["size"]
    if size is not None and size != len(annotation.rows):
        annotation.warnings.append(
            f"{path.name}: header says {size} rows, data file has {len(annotation.rows)}"
        )
    return annotation


def read_annotation_header(path: str | os.PathLike) -> Annotation:
    """The scheme of a NOVA ``.annotation`` without its rows; checks that the data file exists.

    Cheap (the XML only), so ``scan`` can check every annotation of a corpus.
    """
    path = Path(path)
    annotation = _read_header(path)["annotation"]
    _existing_data_file(path)
    return annotation


def _existing_data_file(path: Path) -> Path:
    data_file = data_path(path)
    if not data_file.is_file():
        raise NovaFormatError(f"{path}: data file {data_file.name} is missing")
    return data_file


def _read_header(path: Path) -> dict:
    if not path.is_file():
        raise NovaFormatError(f"{path}: annotation file not found")
    text, _ = decode_text(path.read_bytes())
    try:
        root = ET.fromstring(text)
    except ET.ParseError as error:
        raise NovaFormatError(f"{path}: not valid NOVA XML ({error})") from None
    if root.tag != "annotation":
        raise NovaFormatError(f"{path}: root element is <{root.tag}>, expected <annotation>")
    info, scheme = root.find("info"), root.find("scheme")
    if scheme is None:
        raise NovaFormatError(f"{path}: no <scheme> element")
    ftype = (info.get("ftype", "ASCII") if info is not None else "ASCII").upper()
    if ftype not in ("ASCII", "BINARY"):
        raise NovaFormatError(f"{path}: unknown ftype {ftype!r} (expected ASCII or BINARY)")
    size_text = info.get("size") if info is not None else None
    number = _HeaderNumbers(path)
    meta_el = root.find("meta")
    meta = dict(meta_el.attrib) if meta_el is not None else {}
    file_scheme, file_role, file_annotator = parse_annotation_filename(path)
    try:
        kind = SchemeType(scheme.get("type", "").upper())
    except ValueError:
        raise NovaFormatError(f"{path}: unknown scheme type {scheme.get('type')!r}") from None
    items = {
        int(number.read(item.get("id"), "item id", integer=True)): item.get("name", "")
        for item in scheme.findall("item")
    }
    sr = number.optional(scheme.get("sr"), "sr") if kind is SchemeType.CONTINUOUS else None
    if kind is SchemeType.CONTINUOUS and not (sr and 0 < sr < math.inf):
        raise NovaFormatError(f"{path}: continuous scheme without a positive, finite sr attribute")
    annotation = Annotation(
        scheme=scheme.get("name") or file_scheme,
        type=kind,
        items=items,
        sr=sr,
        min_score=number.optional(scheme.get("min"), "min"),
        max_score=number.optional(scheme.get("max"), "max"),
        role=meta.pop("role", None) or file_role,
        annotator=meta.pop("annotator", None) or file_annotator,
        meta=meta,
    )
    size = number.optional(size_text, "info size", integer=True)
    size = None if size is None else int(size)
    return {"annotation": annotation, "binary": ftype == "BINARY", "size": size}


class _HeaderNumbers:
    """Reads numeric header attributes, failing with the file and attribute named."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self, text: str | None, what: str, integer: bool = False) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise NovaFormatError(f"{self.path}: {what} {text!r} is not a number") from None
        if integer and not (math.isfinite(value) and value.is_integer() and abs(value) < 2**31):
            raise NovaFormatError(f"{self.path}: {what} {text!r} is not a 32-bit integer")
        return value

    def optional(self, text: str | None, what: str, integer: bool = False) -> float | None:
        return None if text in (None, "") else self.read(text, what, integer)


def parse_number(text: str) -> float:
    """Parse a number as NOVA/.NET/C++ write it: NaN/inf spellings and a decimal comma.

    Only whole spellings count (``-nan(ind)``, ``1.#QNAN``, ``1.#INF``, ``∞``): text that
    merely contains "nan" (``banana``) is not a number and raises ValueError.
    """
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        if _NAN_SPELLING.fullmatch(text):
            return math.nan
        if _INF_SPELLING.fullmatch(text):
            return -math.inf if text.startswith("-") else math.inf
        return float(text.replace(",", "."))  # decimal comma from some locales


def _parse_ascii(text: str, kind: SchemeType, source: Path) -> list:
    rows: list = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.rstrip("\r\n").split(";")
        try:
            row = _ascii_row(fields, kind)
        except (ValueError, IndexError, OverflowError):
            raise NovaFormatError(f"{source}:{number}: cannot read row {line!r}") from None
        if isinstance(row, Label):
            check_span(row.start, row.end, f"{source}:{number}", NovaFormatError)
        rows.append(row)
    return rows


def _ascii_row(fields: list[str], kind: SchemeType) -> Label | Score:
    if kind is SchemeType.CONTINUOUS:
        return Score(parse_number(fields[0]), parse_number(fields[1]) if len(fields) > 1 else 1.0)
    start, end = parse_number(fields[0]), parse_number(fields[1])
    if kind is SchemeType.DISCRETE:
        conf = parse_number(fields[3]) if len(fields) > 3 else 1.0
        return Label(start, end, int(parse_number(fields[2])), conf)
    if len(fields) >= 4:  # a free label may itself contain ';'
        return Label(start, end, ";".join(fields[2:-1]), parse_number(fields[-1]))
    return Label(start, end, fields[2] if len(fields) > 2 else "", 1.0)


def _parse_binary(data: bytes, annotation: Annotation, size: int | None, source: Path) -> list:
    kind = annotation.type
    if kind is SchemeType.FREE:
        rows, recovered = _parse_free_binary(data, size, source)
        if recovered:
            annotation.warnings.append(
                f"{source.name}: binary FREE labels store character counts, not byte "
                "counts (NOVA writer defect); recovered by decoding UTF-8 characters"
            )
        return rows
    dtype = _DISCRETE_BINARY if kind is SchemeType.DISCRETE else _CONTINUOUS_BINARY
    if len(data) % dtype.itemsize:
        raise NovaFormatError(
            f"{source}: {len(data)} bytes is not a whole number of {dtype.itemsize}-byte "
            f"{kind.value} rows (the file ends mid-row at byte "
            f"{len(data) - len(data) % dtype.itemsize})"
        )
    table = np.frombuffer(data, dtype=dtype)
    if kind is SchemeType.DISCRETE:
        return [_discrete_binary_row(r, i * dtype.itemsize, source) for i, r in enumerate(table)]
    return [Score(float(r["score"]), float(r["conf"])) for r in table]


def _discrete_binary_row(record: np.void, offset: int, source: Path) -> Label:
    """One binary DISCRETE row as a Label; bad times name the row's byte offset."""
    start, end = float(record["from"]), float(record["to"])
    check_span(start, end, f"{source}: byte {offset}", NovaFormatError)
    return Label(start, end, int(record["id"]), float(record["conf"]))


class _Desync(Exception):
    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


def _parse_free_binary(data: bytes, size: int | None, source: Path) -> tuple[list, bool]:
    """Read binary FREE rows; return (rows, recovered_from_length_defect)."""
    try:
        strict = _free_rows(data, length_is_chars=False)
    except _Desync as error:
        strict, strict_error = None, error
    if strict is not None and (size is None or len(strict) == size):
        return strict, False
    try:
        recovered = _free_rows(data, length_is_chars=True)
    except _Desync:
        recovered = None
    if recovered is not None and (size is None or len(recovered) == size or strict is None):
        return recovered, True
    if strict is not None:
        return strict, False
    raise NovaFormatError(
        f"{source}: binary FREE data desynchronised at byte {strict_error.offset} "
        f"({strict_error.reason}); the file is damaged or not a NOVA FREE annotation"
    )


def _free_rows(data: bytes, length_is_chars: bool) -> list[Label]:
    rows, offset = [], 0
    while offset < len(data):
        if offset + _FREE_HEADER.size > len(data):
            raise _Desync(offset, "file ends inside a row header")
        start, end, length = _FREE_HEADER.unpack_from(data, offset)
        if not (0.0 <= start <= end <= MAX_PLAUSIBLE_TIME_S):
            raise _Desync(offset, f"implausible times {start!r}..{end!r}")
        offset += _FREE_HEADER.size
        label, offset = _free_label(data, offset, length, length_is_chars)
        if offset + _FLOAT32.size > len(data):
            raise _Desync(offset, "file ends before a label's confidence")
        (conf,) = _FLOAT32.unpack_from(data, offset)
        offset += _FLOAT32.size
        rows.append(Label(start, end, label, float(conf)))
    return rows


def _free_label(data: bytes, offset: int, length: int, length_is_chars: bool) -> tuple[str, int]:
    if length > len(data) - offset:
        raise _Desync(offset, f"label length {length} runs past the end of the file")
    if not length_is_chars:
        raw = data[offset : offset + length]
        return decode_text(raw)[0], offset + length
    # The defective writer stored `length` characters' worth of UTF-8 bytes.
    for n_bytes in range(length, min(4 * length, len(data) - offset) + 1):
        try:
            text = data[offset : offset + n_bytes].decode("utf-8")
        except UnicodeDecodeError:
            continue
        if len(text) == length:
            return text, offset + n_bytes
    raise _Desync(offset, f"no UTF-8 text of {length} characters here")


# --- writing -----------------------------------------------------------------------


def write_annotation(
    path: str | os.PathLike,
    annotation: Annotation,
    binary: bool = False,
    encoding: str = "utf-8",
) -> Path:
    """Write ``path`` (``.annotation``) and its ``.annotation~`` data file atomically.

    ``encoding`` applies to the XML and to ASCII data (NOVA itself writes cp1252);
    binary FREE labels are always UTF-8 with their byte length (no NOVA defect).
    """
    path = Path(path)
    if not path.name.endswith(ANNOTATION_SUFFIX):
        raise ValueError(f"{path}: a NOVA annotation file name must end in {ANNOTATION_SUFFIX}")
    data = _binary_data(annotation) if binary else _ascii_data(annotation).encode(encoding)
    header = _header_xml(annotation, binary, encoding).encode(encoding)
    atomic_write_many([(data_path(path), data), (path, header)])
    return path


def _header_xml(annotation: Annotation, binary: bool, encoding: str) -> str:
    root = ET.Element("annotation", {"ssi-v": SSI_VERSION})
    ET.SubElement(
        root, "info", {"ftype": "BINARY" if binary else "ASCII", "size": str(len(annotation.rows))}
    )
    meta = dict(annotation.meta)
    if annotation.role:
        meta["role"] = annotation.role
    if annotation.annotator:
        meta["annotator"] = annotation.annotator
    if meta:
        ET.SubElement(root, "meta", meta)
    scheme = ET.SubElement(
        root, "scheme", {"name": annotation.scheme, "type": annotation.type.value}
    )
    if annotation.type is SchemeType.CONTINUOUS:
        scheme.set("sr", format_number(annotation.sr))
        scheme.set(
            "min", format_number(annotation.min_score if annotation.min_score is not None else 0.0)
        )
        scheme.set(
            "max", format_number(annotation.max_score if annotation.max_score is not None else 1.0)
        )
    for item_id, name in sorted(annotation.items.items()):
        ET.SubElement(scheme, "item", {"name": name, "id": str(item_id)})
    ET.indent(root, space="    ")
    body = ET.tostring(root, encoding="unicode")
    return f'<?xml version="1.0" encoding="{encoding}"?>\n{body}\n'


def format_number(value: float) -> str:
    """Shortest text that reads back to the same float; NaN as .NET writes it."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def _ascii_data(annotation: Annotation) -> str:
    lines = []
    for row in annotation.rows:
        if annotation.type is SchemeType.CONTINUOUS:
            lines.append(f"{format_number(row.score)};{format_number(row.conf)}")
            continue
        label = str(int(row.label)) if annotation.type is SchemeType.DISCRETE else str(row.label)
        if "\n" in label or "\r" in label:
            raise ValueError(
                f"free label {label!r} contains a line break; NOVA ASCII cannot hold it"
            )
        lines.append(
            f"{format_number(row.start)};{format_number(row.end)};{label};{format_number(row.conf)}"
        )
    return "".join(line + "\n" for line in lines)


def _binary_data(annotation: Annotation) -> bytes:
    if annotation.type is SchemeType.DISCRETE:
        table = np.array(
            [(r.start, r.end, int(r.label), r.conf) for r in annotation.rows],
            dtype=_DISCRETE_BINARY,
        )
        return table.tobytes()
    if annotation.type is SchemeType.CONTINUOUS:
        table = np.array([(r.score, r.conf) for r in annotation.rows], dtype=_CONTINUOUS_BINARY)
        return table.tobytes()
    chunks = []
    for row in annotation.rows:
        label = str(row.label).encode("utf-8")
        chunks.append(
            _FREE_HEADER.pack(row.start, row.end, len(label)) + label + _FLOAT32.pack(row.conf)
        )
    return b"".join(chunks)
