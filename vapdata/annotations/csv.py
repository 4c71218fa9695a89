"""NOVA CSV exports and MultiMediate ``*.annotation.csv`` files.

NOVA exports label names, not ids, ``;``-separated, times in seconds:
discrete/free ``start;stop;label;conf``, continuous ``start;score;conf``. The
MultiMediate transcripts (``<role>.audio.transcript.annotation.csv``) are the same
shape as a free export (``start;end;text;conf``, no header), and so is its
``language.annotation.csv`` (which may also hold just the language name, ``English``).
A header line, if present, is skipped. Times are checked as every annotation reader
checks them (:mod:`vapdata.annotations.validate`); a bad row raises
:class:`AnnotationFormatError` naming the file and line.
"""

from __future__ import annotations

import os
from pathlib import Path

from vapdata.annotations.nova import (
    Annotation,
    Label,
    SchemeType,
    Score,
    format_number,
    parse_number,
)
from vapdata.annotations.validate import AnnotationFormatError, check_span, check_time
from vapdata.fsutil import atomic_write_bytes, read_text

TRANSCRIPT_SCHEME = "transcript"


def read_nova_csv(
    path: str | os.PathLike,
    type: SchemeType | str | None = None,
    scheme: str | None = None,
) -> Annotation:
    """Read a NOVA CSV export; ``type`` defaults to CONTINUOUS for 3 columns, else FREE.

    For DISCRETE, ids are given to the label names in order of first appearance.
    Continuous ``sr`` is taken from the spacing of the start times.
    """
    path = Path(path)
    table = _rows(path)
    kind = SchemeType(type) if type else _guess_type(table)
    name = scheme or path.name.split(".")[0]
    if kind is SchemeType.CONTINUOUS:
        return _continuous(table, name, path)
    items: dict[str, int] = {}
    rows = []
    for number, fields in table:
        try:
            start, end = parse_number(fields[0]), parse_number(fields[1])
            label = (
                ";".join(fields[2:-1])
                if len(fields) >= 4
                else (fields[2] if len(fields) > 2 else "")
            )
            conf = parse_number(fields[-1]) if len(fields) >= 4 else 1.0
        except (ValueError, IndexError):
            raise _row_error(path, number, fields) from None
        check_span(start, end, f"{path}:{number}")
        if kind is SchemeType.DISCRETE:
            label = items.setdefault(label, len(items))
        rows.append(Label(start, end, label, conf))
    id_to_name = {i: n for n, i in items.items()}
    return Annotation(name, kind, rows=rows, items=id_to_name)


def _row_error(path: Path, number: int, fields: list[str]) -> AnnotationFormatError:
    return AnnotationFormatError(f"{path}:{number}: cannot read row {';'.join(fields)!r}")


def _rows(path: Path, header: bool = True) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the non-empty lines; with ``header``, a first line
    without any number (``start;end;label;conf``) is dropped."""
    lines = [(n, line.split(";")) for n, line in enumerate(read_text(path).splitlines(), 1)]
    lines = [(n, f) for n, f in lines if any(x.strip() for x in f)]
    if header and lines and _is_header(lines[0][1]):
        lines = lines[1:]
    return lines


def _is_header(fields: list[str]) -> bool:
    return not any(_is_number(f) for f in fields)


def _is_number(text: str) -> bool:
    try:
        parse_number(text)
    except ValueError:
        return False
    return True


def _guess_type(table: list[tuple[int, list[str]]]) -> SchemeType:
    if table and len(table[0][1]) == 3 and all(_is_number(x) for x in table[0][1]):
        return SchemeType.CONTINUOUS
    return SchemeType.FREE


def _continuous(table: list[tuple[int, list[str]]], name: str, path: Path) -> Annotation:
    starts, rows = [], []
    for number, fields in table:
        try:
            starts.append(parse_number(fields[0]))
            rows.append(
                Score(parse_number(fields[1]), parse_number(fields[2]) if len(fields) > 2 else 1.0)
            )
        except (ValueError, IndexError):
            raise _row_error(path, number, fields) from None
        check_time(starts[-1], f"{path}:{number}")
    if len(starts) < 2 or starts[1] <= starts[0]:
        raise AnnotationFormatError(
            f"{path}: cannot tell the sample rate: the first two start times must increase"
        )
    sr = round(1.0 / (starts[1] - starts[0]), 6)
    if not sr > 0:
        raise AnnotationFormatError(f"{path}: start times {starts[:2]} give no usable sample rate")
    return Annotation(name, SchemeType.CONTINUOUS, rows=rows, sr=sr)


def write_nova_csv(
    path: str | os.PathLike, annotation: Annotation, encoding: str = "utf-8"
) -> Path:
    """Write an annotation as NOVA exports it (label names, no header); atomic."""
    lines = []
    for i, row in enumerate(annotation.rows):
        if annotation.type is SchemeType.CONTINUOUS:
            start = i / annotation.sr
            lines.append(
                f"{format_number(start)};{format_number(row.score)};{format_number(row.conf)}"
            )
        else:
            label = annotation.label_name(row.label)
            lines.append(
                f"{format_number(row.start)};{format_number(row.end)};{label};{format_number(row.conf)}"
            )
    atomic_write_bytes(path, "".join(line + "\n" for line in lines).encode(encoding))
    return Path(path)


def read_transcript(path: str | os.PathLike) -> Annotation:
    """A MultiMediate ``<role>.audio.transcript.annotation.csv`` as a FREE annotation."""
    return read_nova_csv(path, type=SchemeType.FREE, scheme=TRANSCRIPT_SCHEME)


def read_label_csv(path: str | os.PathLike) -> str | None:
    """The first non-empty label of a one-label ``*.annotation.csv`` (e.g. the language).

    A file of one line (``English``) is that label; otherwise a first line that is no
    number is a header.
    """
    lines = _rows(Path(path), header=False)
    if len(lines) > 1 and _is_header(lines[0][1]):
        lines = lines[1:]
    for _, fields in lines:
        labels = [f.strip() for f in fields if f.strip() and not _is_number(f)]
        if labels:
            return labels[0]
    return None
