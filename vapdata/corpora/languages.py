"""Session languages from corpus metadata, never from the recording site.

Sources: the NoXi metadata sheet ``NoXi_MetaData.xlsx`` (a sheet with ``session_id``
and ``Language`` columns), a CSV version of it, and MultiMediate's per-session
``language.annotation.csv``. Names are normalised to ISO 639-1 codes.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pandas as pd

from vapdata.annotations.csv import read_label_csv

# Language names (English and native) and ISO 639-2/3 codes -> ISO 639-1.
_LANGUAGE_CODES = {
    "english": "en", "eng": "en", "anglais": "en", "englisch": "en",
    "french": "fr", "fra": "fr", "fre": "fr", "français": "fr", "francais": "fr",
    "französisch": "fr",
    "german": "de", "deu": "de", "ger": "de", "deutsch": "de", "allemand": "de",
    "spanish": "es", "spa": "es", "español": "es", "espagnol": "es",
    "italian": "it", "ita": "it", "italiano": "it",
    "arabic": "ar", "ara": "ar",
    "indonesian": "id", "ind": "id", "bahasa indonesia": "id",
    "japanese": "ja", "jpn": "ja", "日本語": "ja",
    "chinese": "zh", "zho": "zh", "chi": "zh", "mandarin": "zh", "中文": "zh",
    "portuguese": "pt", "por": "pt", "dutch": "nl", "nld": "nl", "russian": "ru",
    "rus": "ru", "korean": "ko", "kor": "ko", "turkish": "tr", "tur": "tr",
    "polish": "pl", "pol": "pl", "greek": "el", "hindi": "hi", "persian": "fa",
}  # fmt: skip
_ISO_639_1 = set(_LANGUAGE_CODES.values())
METADATA_SUFFIXES = (".xlsx", ".xls", ".csv")
LANGUAGE_ANNOTATION = "language.annotation.csv"


def normalise_language(value: object) -> str | None:
    """ISO 639-1 code for a language name or code; None when empty or not recognised."""
    if value is None or (isinstance(value, float) and pd.isna(value)):
        return None
    text = str(value).strip().lower()
    if not text:
        return None
    text = re.split(r"[(/,]", text)[0].strip()  # "English (UK)", "fr/en" -> first
    if text in _ISO_639_1:
        return text
    if "-" in text or "_" in text:  # "en-GB", "ja_JP"
        head = re.split(r"[-_]", text)[0]
        if head in _ISO_639_1:
            return head
    return _LANGUAGE_CODES.get(text)


def session_key(value: object) -> str | None:
    """The 3-digit session number of a metadata cell (``1``, ``"001"``, ``001_2016-..``)."""
    if value is None or (isinstance(value, float) and pd.isna(value)):
        return None
    if isinstance(value, (int, float)):
        return f"{int(value):03d}"
    match = re.match(r"\s*(\d{1,3})(?:\D|$)", str(value))
    return f"{int(match.group(1)):03d}" if match else str(value).strip()


def find_metadata_files(root: str | os.PathLike, max_depth: int = 2) -> list[Path]:
    """Metadata sheets (``*metadata*.xlsx|xls|csv``) in ``root`` and up to ``max_depth`` below."""
    root = Path(root)
    found = []
    for depth in range(max_depth + 1):
        for path in sorted(root.glob("/".join(["*"] * (depth + 1)))):
            name = path.name.lower()
            if path.is_file() and "metadata" in name and path.suffix.lower() in METADATA_SUFFIXES:
                found.append(path)
    return found


def read_language_table(path: str | os.PathLike) -> dict[str, str | None]:
    """Session number -> raw language text from a metadata sheet (xlsx or CSV).

    The first sheet having both a ``session_id`` and a ``language`` column (any case)
    is used. Raises ValueError when no sheet has them or the file is no spreadsheet.
    """
    path = Path(path)
    for frame in _sheets(path).values():
        columns = {str(c).strip().lower().replace(" ", "_"): c for c in frame.columns}
        if "session_id" in columns and "language" in columns:
            table = {}
            for sid, lang in zip(frame[columns["session_id"]], frame[columns["language"]]):
                key = session_key(sid)
                if key is not None:
                    table[key] = None if pd.isna(lang) else str(lang).strip()
            return table
    raise ValueError(f"{path}: no sheet with 'session_id' and 'Language' columns")


def _sheets(path: Path) -> dict[str, pd.DataFrame]:
    """Every sheet of an xlsx/xls (one for a CSV); ValueError naming the file if unreadable."""
    try:
        if path.suffix.lower() == ".csv":
            return {"csv": pd.read_csv(path, sep=None, engine="python", dtype=str)}
        return pd.read_excel(path, sheet_name=None, dtype=object)
    except Exception as error:  # noqa: BLE001 - pandas' engines raise many kinds on bad files
        raise ValueError(
            f"{path}: not a readable spreadsheet ({type(error).__name__}: {error})"
        ) from None


def load_language_tables(root: str | os.PathLike) -> tuple[dict[str, str | None], list[str]]:
    """Merged language table of every metadata file under ``root``, plus notes on problems."""
    table: dict[str, str | None] = {}
    notes = []
    for path in find_metadata_files(root):
        try:
            table.update(read_language_table(path))
        except (ValueError, OSError) as error:
            notes.append(f"metadata {path.name} not used: {error}")
    return table, notes


def language_from_annotation(folder: Path | None) -> str | None:
    """Raw language text of a MultiMediate session's ``language.annotation.csv``, if any."""
    if folder is None:
        return None
    path = folder / LANGUAGE_ANNOTATION
    return read_label_csv(path) if path.is_file() else None
