"""NOVA annotation reader/writer: round trips for every type and encoding, and the defects."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from vapdata.annotations.nova import (
    GARBAGE,
    Annotation,
    Label,
    NovaFormatError,
    SchemeType,
    Score,
    annotation_filename,
    data_path,
    parse_annotation_filename,
    parse_number,
    read_annotation,
    read_annotation_header,
    write_annotation,
)


def voiceactivity() -> Annotation:
    return Annotation(
        scheme="voiceactivity",
        type="DISCRETE",
        items={0: "VOICE", 1: "BREATH"},
        rows=[
            (0.5, 1.25, 0, 1.0),
            (1.5, 1.75, 1, 0.5),
            (2.0, 3.5, 0, 1.0),
            (4.0, 4.5, GARBAGE, 1.0),
        ],
        role="expert",
        annotator="synth",
    )


def transcription() -> Annotation:
    return Annotation(
        scheme="transcription",
        type=SchemeType.FREE,
        rows=[(0.5, 1.25, "bonjour à tous", 1.0), (2.0, 3.5, "ça; va?", 0.75), (4.0, 5.0, "", 1.0)],
        role="novice",
        annotator="gold",
    )


def engagement() -> Annotation:
    return Annotation(
        scheme="engagement",
        type=SchemeType.CONTINUOUS,
        sr=25.0,
        min_score=0.0,
        max_score=1.0,
        rows=[(0.25, 1.0), (math.nan, 0.0), (0.75, 0.5)],
        role="expert",
        annotator="rater1",
    )


def assert_same(read: Annotation, written: Annotation) -> None:
    assert read.scheme == written.scheme
    assert read.type is written.type
    assert read.items == written.items
    assert read.role == written.role and read.annotator == written.annotator
    assert len(read.rows) == len(written.rows)
    for got, want in zip(read.rows, written.rows):
        for g, w in zip(got, want):
            if isinstance(w, float) and math.isnan(w):
                assert math.isnan(g)
            else:
                assert g == w


@pytest.mark.parametrize("make", [voiceactivity, transcription, engagement])
@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("encoding", ["utf-8", "cp1252"])
def test_round_trip_every_type_and_encoding(tmp_path, make, binary, encoding):
    written = make()
    path = tmp_path / annotation_filename(written.scheme, written.role, written.annotator)
    write_annotation(path, written, binary=binary, encoding=encoding)
    assert data_path(path).is_file()
    read = read_annotation(path)
    assert_same(read, written)
    assert read.warnings == []


def test_cp1252_text_is_really_windows_ansi_and_reads_back(tmp_path):
    written = transcription()
    path = tmp_path / "transcription.novice.gold.annotation"
    write_annotation(path, written, encoding="cp1252")
    raw = data_path(path).read_bytes()
    assert "à".encode("cp1252") in raw and "à".encode() not in raw
    assert read_annotation(path).rows[0].label == "bonjour à tous"


def test_header_without_encoding_declaration_in_ansi(tmp_path):
    """NOVA writes `<?xml version="1.0" ?>` and Windows-1252 text: item names must survive."""
    path = tmp_path / "emotion.expert.nova.annotation"
    path.write_bytes(
        '<?xml version="1.0" ?>\n<annotation ssi-v="3">\n  <info ftype="ASCII" size="1" />\n'
        '  <meta annotator="nova" role="expert" />\n'
        '  <scheme name="emotion" type="DISCRETE" color="#FFFFFFFF">\n'
        '    <item name="Gaieté" id="5" color="#FF000000" />\n  </scheme>\n</annotation>\n'.encode(
            "cp1252"
        )
    )
    data_path(path).write_bytes(b"1.5;2.5;5;1\r\n")
    ann = read_annotation(path)
    assert ann.items == {5: "Gaieté"}
    assert ann.rows == [Label(1.5, 2.5, 5, 1.0)]
    assert ann.segments(["Gaieté"]) == [(1.5, 2.5)]


def test_segments_skip_garbage_and_empty_and_filter_labels():
    assert voiceactivity().segments() == [(0.5, 1.25), (1.5, 1.75), (2.0, 3.5)]
    assert voiceactivity().segments(["VOICE"]) == [(0.5, 1.25), (2.0, 3.5)]
    assert voiceactivity().segments([1]) == [(1.5, 1.75)]
    assert transcription().segments() == [(0.5, 1.25), (2.0, 3.5)]
    with pytest.raises(ValueError):
        engagement().segments()


def test_continuous_scores_and_nan_spellings(tmp_path):
    path = tmp_path / "engagement.expert.r.annotation"
    write_annotation(path, engagement())
    data_path(path).write_text("0.5;1\nNaN;0\n-nan(ind);0\n0,25;1\n")
    values, confs = read_annotation(path).scores()
    assert values.dtype == np.float32
    assert values[0] == 0.5 and np.isnan(values[1]) and np.isnan(values[2]) and values[3] == 0.25
    assert confs.tolist() == [1, 0, 0, 1]


def defective_free_bytes(rows: list[tuple[float, float, str, float]]) -> bytes:
    """Binary FREE data as NOVA's writer produces it: character count, then UTF-8 bytes."""
    out = b""
    for start, end, text, conf in rows:
        out += struct.pack("<ddI", start, end, len(text)) + text.encode("utf-8")
        out += struct.pack("<f", conf)
    return out


def write_binary_free_header(path, size: int) -> None:
    path.write_text(
        '<?xml version="1.0" ?>\n<annotation ssi-v="3">'
        f'<info ftype="BINARY" size="{size}" />'
        '<scheme name="transcription" type="FREE" /></annotation>'
    )


def test_binary_free_length_defect_is_recovered(tmp_path):
    rows = [(0.5, 1.0, "Grüße", 1.0), (1.5, 2.0, "日本語です", 0.5), (3.0, 4.0, "ok", 1.0)]
    path = tmp_path / "transcription.expert.nova.annotation"
    write_binary_free_header(path, len(rows))
    data_path(path).write_bytes(defective_free_bytes(rows))
    ann = read_annotation(path)
    assert [r.label for r in ann.rows] == ["Grüße", "日本語です", "ok"]
    assert [(r.start, r.end) for r in ann.rows] == [(0.5, 1.0), (1.5, 2.0), (3.0, 4.0)]
    assert any("defect" in w for w in ann.warnings)


def test_binary_free_damage_is_reported_with_byte_offset(tmp_path):
    good = struct.pack("<ddI", 0.5, 1.0, 2) + b"ok" + struct.pack("<f", 1.0)
    damaged = good + struct.pack("<dd", 2.0, 1e300) + b"\x01\x00"  # second row is junk
    path = tmp_path / "transcription.expert.nova.annotation"
    write_binary_free_header(path, 2)
    data_path(path).write_bytes(damaged)
    with pytest.raises(NovaFormatError, match=f"byte {len(good)}"):
        read_annotation(path)


def test_binary_discrete_truncated_file_is_rejected(tmp_path):
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity(), binary=True)
    data_path(path).write_bytes(data_path(path).read_bytes()[:-3])
    with pytest.raises(NovaFormatError, match="mid-row"):
        read_annotation(path)


def test_discrete_binary_layout_is_24_bytes_little_endian(tmp_path):
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity(), binary=True)
    raw = data_path(path).read_bytes()
    assert len(raw) == 24 * 4
    assert struct.unpack_from("<ddif", raw, 0) == (0.5, 1.25, 0, 1.0)


def test_write_is_atomic_and_refuses_bad_names(tmp_path):
    with pytest.raises(ValueError):
        write_annotation(tmp_path / "x.txt", voiceactivity())
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity())
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, path.name + "~"]


def test_missing_data_file_and_bad_xml_are_clear_errors(tmp_path):
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity())
    data_path(path).unlink()
    with pytest.raises(NovaFormatError, match="missing"):
        read_annotation(path)
    path.write_text("<annotation><info")
    with pytest.raises(NovaFormatError, match="XML"):
        read_annotation(path)


def test_header_only_read_checks_the_data_file_exists(tmp_path):
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity())
    data_path(path).write_bytes(b"\xff" * 7)  # the rows are not read
    header = read_annotation_header(path)
    assert header.items == voiceactivity().items and header.rows == []
    data_path(path).unlink()
    with pytest.raises(NovaFormatError, match="missing"):
        read_annotation_header(path)


@pytest.mark.parametrize(
    "attributes, message",
    [
        ('sr="fast"', "sr 'fast' is not a number"),
        ('sr="inf"', "positive, finite sr"),
        ('sr="25"><item name="x" id="1.5"/', "item id '1.5' is not a 32-bit integer"),
    ],
)
def test_bad_header_numbers_name_the_attribute(tmp_path, attributes, message):
    path = tmp_path / "engagement.expert.r.annotation"
    path.write_text(
        f'<annotation><scheme name="e" type="CONTINUOUS" {attributes}></scheme></annotation>'
    )
    data_path(path).write_text("0.5;1\n")
    with pytest.raises(NovaFormatError, match=message):
        read_annotation(path)


def test_nan_spellings_are_whole_words():
    assert math.isnan(parse_number("1.#QNAN")) and parse_number("-1.#INF") == -math.inf
    with pytest.raises(ValueError):
        parse_number("banana")


def test_size_mismatch_is_a_warning(tmp_path):
    path = tmp_path / "voiceactivity.expert.synth.annotation"
    write_annotation(path, voiceactivity())
    data_path(path).write_text("0.5;1.0;0;1\n")
    ann = read_annotation(path)
    assert len(ann.rows) == 1 and "header says 4 rows" in ann.warnings[0]


def test_file_name_parts():
    assert parse_annotation_filename("voiceactivity.expert.system.annotation~") == (
        "voiceactivity",
        "expert",
        "system",
    )
    assert parse_annotation_filename("a.b.novice.x.annotation") == ("a.b", "novice", "x")


def test_continuous_needs_sr():
    with pytest.raises(ValueError):
        Annotation("engagement", "CONTINUOUS", rows=[Score(0.1)])
