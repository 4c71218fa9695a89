"""Fault injection on inputs: bad annotation times, bad media in scan, manifest id clashes,
corpus roots named like sessions, bare language names, and fuzzed annotation readers.

Every fault must give the right result or one clear error naming the file and the row
(or byte); never a silently wrong segment, never another exception.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
import soundfile as sf
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from trees import layout_a_session, layout_b_session, layout_c_session

from vapdata.annotations.csv import read_nova_csv, read_transcript
from vapdata.annotations.nova import (
    Annotation,
    Label,
    NovaFormatError,
    SchemeType,
    data_path,
    read_annotation,
    write_annotation,
)
from vapdata.annotations.vadtxt import read_vad_txt
from vapdata.annotations.validate import MAX_PLAUSIBLE_TIME_S, AnnotationFormatError
from vapdata.cli import main
from vapdata.corpora import ManifestError, discover
from vapdata.corpora.scan import scan
from vapdata.va import session_va

BAD_TIMES = ["NaN", "inf", "-inf", "banana", "1e300"]
VA_HEADER = (
    '<?xml version="1.0" encoding="utf-8"?>\n<annotation ssi-v="3">\n'
    '  <info ftype="{ftype}" size="{size}" />\n'
    '  <scheme name="voiceactivity" type="{type}">\n'
    '    <item name="VOICE" id="0" />\n  </scheme>\n</annotation>\n'
)
FUZZ = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def nova_header(path, ftype="ASCII", kind="DISCRETE", size=2):
    path.write_text(VA_HEADER.format(ftype=ftype, size=size, type=kind))
    return path


# --- bad annotation times -------------------------------------------------------------


@pytest.mark.parametrize("bad", BAD_TIMES)
def test_nova_ascii_bad_time_names_file_and_line(tmp_path, bad):
    path = nova_header(tmp_path / "voiceactivity.expert.gold.annotation")
    data_path(path).write_text(f"0.5;1.0;0;1\n2.0;{bad};0;1\n")
    with pytest.raises(NovaFormatError, match=r"annotation~:2: "):
        read_annotation(path)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300])
def test_nova_binary_bad_time_names_the_byte(tmp_path, bad):
    path = tmp_path / "voiceactivity.expert.gold.annotation"
    rows = [Label(0.5, 1.0, 0, 1.0), Label(2.0, bad, 0, 1.0)]
    write_annotation(path, Annotation("voiceactivity", "DISCRETE", rows, {0: "VOICE"}), binary=True)
    with pytest.raises(NovaFormatError, match=r"annotation~: byte 24: time"):
        read_annotation(path)
    free = Annotation("transcription", "FREE", [Label(0.5, 1.0, "hi"), Label(2.0, bad, "yo")])
    write_annotation(path, free, binary=True)  # 2nd row at 20 (header) + 2 (label) + 4 (conf)
    with pytest.raises(NovaFormatError, match=r"desynchronised at byte 26 \(implausible times"):
        read_annotation(path)


@pytest.mark.parametrize("bad", BAD_TIMES)
@pytest.mark.parametrize("reader", [read_nova_csv, read_transcript])
def test_csv_bad_time_names_file_and_line(tmp_path, bad, reader):
    path = tmp_path / "expert.audio.transcript.annotation.csv"
    path.write_text(f"0.5;1.0;hello;1\n{bad};3.0;world;1\n")
    with pytest.raises(AnnotationFormatError, match=r"transcript.annotation.csv:2: "):
        reader(path)


@pytest.mark.parametrize("bad", BAD_TIMES)
def test_vad_txt_bad_time_names_file_and_line(tmp_path, bad):
    path = tmp_path / "vad_expert.txt"
    path.write_text(f"a 0.0 1.0 [speech]\na 1.0 {bad} [silence]\n")
    with pytest.raises(AnnotationFormatError, match=r"vad_expert.txt:2: "):
        read_vad_txt(path)


def test_end_before_start_fails_every_format(tmp_path):
    nova = nova_header(tmp_path / "voiceactivity.expert.gold.annotation")
    data_path(nova).write_text("0.5;1.0;0;1\n3.0;2.0;0;1\n")
    csv_file = tmp_path / "x.annotation.csv"
    csv_file.write_text("3.0;2.0;word;1\n")
    vad = tmp_path / "vad_expert.txt"
    vad.write_text("a 3.0 2.0 [speech]\n")
    for read, path, where in [
        (read_annotation, nova, "annotation~:2"),
        (read_transcript, csv_file, "annotation.csv:1"),
        (read_vad_txt, vad, "vad_expert.txt:1"),
    ]:
        with pytest.raises(AnnotationFormatError, match=f"{where}: segment ends"):
            read(path)


def test_repairs_reach_the_session_warnings(tmp_path):
    """Zero-length rows dropped, a negative start clipped, overlaps merged: each noted."""
    session_dir = layout_c_session(tmp_path, "Paris_05", 5)
    (session_dir / "vad_expert.txt").write_text(
        "a -0.2 0.3 [speech]\na 0.5 0.5 [speech]\na 0.6 0.9 [speech]\na 0.8 1.0 [speech]\n"
    )
    (session,) = discover("noxi", tmp_path)
    va = session_va(session)
    assert va.segments[0] == [(0.0, 0.3), (0.6, 1.0)]
    text = " | ".join(va.warnings)
    assert "vad_expert.txt: 1 zero-length" in text
    assert "vad_expert.txt: 1 segments clipped to the session [0, 1.200] s" in text
    assert "vad_expert.txt: 1 overlapping segments merged" in text
    assert not any("vad_novice" in w for w in va.warnings)  # the clean speaker has none


def test_times_far_outside_the_media_fail_the_session(tmp_path):
    session_dir = layout_c_session(tmp_path, "Paris_06", 6)
    (session_dir / "vad_novice.txt").write_text("b 0.1 0.4 [speech]\nb 500 501 [speech]\n")
    (session,) = discover("noxi", tmp_path)
    with pytest.raises(AnnotationFormatError, match=r"vad_novice.txt: segment 500..501 s lies"):
        session_va(session)


def test_build_reports_repairs_and_mixdown_and_fails_only_the_bad_session(tmp_path):
    root = tmp_path / "root"
    repaired = layout_c_session(root, "Paris_05", 5)
    (repaired / "vad_expert.txt").write_text("a -0.2 0.3 [speech]\na 0.6 0.9 [speech]\n")
    mono, rate = sf.read(repaired / "audio_novice.wav")
    sf.write(repaired / "audio_novice.wav", np.stack([mono] * 6, axis=1), rate)
    broken = layout_c_session(root, "Paris_06", 6)
    (broken / "vad_novice.txt").write_text("b 0.1 0.4 [speech]\nb nan 0.9 [speech]\n")
    out = tmp_path / "out"
    args = ["build", "noxi", "--root", str(root), "--out", str(out), "--no-progress"]
    assert main([*args, "--chunk-s", "1", "--window-s", "1"]) == 1  # one session failed
    report = {s["id"]: s for s in json.loads((out / "build_report.json").read_text())["sessions"]}
    warnings = " | ".join(report["noxi/005"]["warnings"])
    assert "vad_expert.txt: 1 segments clipped to the session" in warnings
    assert "audio_novice.wav: 6 audio channels mixed down to mono" in warnings
    assert report["noxi/006"]["status"] == "failed"
    assert "vad_novice.txt:2: time nan is not a finite number" in report["noxi/006"]["reason"]


# --- bad files in scan ------------------------------------------------------------------


def scan_rows(root, corpus="noxi"):
    return {r.id: r for r in scan(corpus, root).sessions}


def test_scan_flags_random_bytes_in_the_va_annotation(tmp_path):
    folder = layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    rng = np.random.default_rng(0)
    data_path(folder / "voiceactivity.expert.gold.annotation").write_bytes(rng.bytes(300))
    (row,) = scan_rows(tmp_path).values()
    assert not row.usable
    assert any(p.startswith("VA source nova: ") and "expert.gold" in p for p in row.problems)


def test_scan_notes_an_unreadable_annotation_the_build_does_not_use(tmp_path):
    folder = layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    (folder / "engagement.expert.gold.annotation").write_bytes(b"\x89PNG\x00garbage")
    (row,) = scan_rows(tmp_path).values()
    assert row.usable
    assert any("engagement.expert.gold.annotation" in n for n in row.notes)


@pytest.mark.parametrize(
    "name, content, expected",
    [
        ("expert.video.mp4", b"this is a text file\n", "expert video unreadable: cannot open"),
        ("expert.video.mp4", b"", "expert video unreadable: cannot open"),
        ("novice.audio.wav", b"RIFF? no, just text\n", "novice audio"),
        ("novice.audio.wav", b"", "novice audio"),
    ],
)
def test_scan_flags_unreadable_media(tmp_path, capsys, name, content, expected):
    folder = layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    (folder / name).write_bytes(content)
    (row,) = scan_rows(tmp_path).values()
    assert not row.usable and any(p.startswith(expected) for p in row.problems), row.problems
    assert any(str(folder / name) in p for p in row.problems)
    assert main(["scan", "noxi", "--root", str(tmp_path)]) == 0
    assert "UNUSABLE: " + expected in capsys.readouterr().out


def test_scan_flags_audio_without_samples_and_notes_six_channels(tmp_path):
    folder = layout_c_session(tmp_path, "Paris_07", 7)
    sf.write(folder / "audio_expert.wav", np.zeros((16000, 6), np.float32), 16000)
    (row,) = scan_rows(tmp_path).values()
    assert row.usable and any("6 channels" in n for n in row.notes)
    sf.write(folder / "audio_novice.wav", np.zeros(0, np.float32), 16000)
    (row,) = scan_rows(tmp_path).values()
    assert any("has no samples" in p for p in row.problems)


def test_scan_flags_va_times_outside_the_audio(tmp_path):
    folder = layout_c_session(tmp_path, "Paris_08", 8)
    (folder / "vad_expert.txt").write_text("a 90 95 [speech]\n")  # the audio is 1.2 s
    (row,) = scan_rows(tmp_path).values()
    assert not row.usable and any("lies outside the session" in p for p in row.problems)


# --- manifests ------------------------------------------------------------------------


def two_speakers(sid):
    return {
        "id": sid,
        "speakers": [{"role": "a", "audio": "a.wav"}, {"role": "b", "audio": "b.wav"}],
    }


def test_yaml_duplicate_id_names_both_entries(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"sessions": [two_speakers("s1"), two_speakers("s1")]}))
    with pytest.raises(ManifestError, match=r"m.yaml: session #1 \(line 2\) and session #2 \(line 8\) both have id 's1'"):  # fmt: skip
        discover("dyadic", tmp_path, manifest=path)


def test_csv_duplicate_id_names_every_row(tmp_path):
    path = tmp_path / "manifest.csv"
    path.write_text("session,audio\ns1,a.wav\ns1,b.wav\ns2,a.wav\ns1,c.wav\n")
    with pytest.raises(ManifestError, match=r"'s1' has 3 speaker rows \(line 2, line 3, line 5\)"):
        discover("edr", tmp_path)


@pytest.mark.parametrize("ids", [("x/1", "x-1"), ("x.1", "x_1")])
def test_ids_with_one_shard_name_are_refused(tmp_path, ids):
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"sessions": [two_speakers(i) for i in ids]}))
    with pytest.raises(ManifestError, match=r"both become the shard name 'dyadic-x.1'; rename one"):
        discover("dyadic", tmp_path, manifest=path)


def test_empty_ids_are_refused(tmp_path):
    (tmp_path / "manifest.csv").write_text("session,audio\ns1,a.wav\n,b.wav\n")
    with pytest.raises(ManifestError, match="manifest.csv: line 3 has no session id"):
        discover("edr", tmp_path)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"sessions": [two_speakers(None)]}))
    with pytest.raises(ManifestError, match=r"m.yaml: session #1 \(line 2\) has an empty id"):
        discover("dyadic", tmp_path, manifest=path)


def test_broken_manifest_is_one_line_from_the_cli(tmp_path, capsys):
    (tmp_path / "manifest.yaml").write_text("sessions: [unclosed\n")
    assert main(["scan", "dyadic", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "manifest.yaml: not valid YAML" in err and "Traceback" not in err


# --- corpus roots and languages -----------------------------------------------------------


@pytest.mark.parametrize("root_name", ["data_1", "noxi_2", "Paris_3"])
def test_root_named_like_a_session_still_finds_the_sessions_inside(tmp_path, root_name):
    root = tmp_path / root_name
    layout_c_session(root / "third", "Paris_04", 4)
    layout_b_session(root / "mm", "noxi", "train", 2, "English")
    assert [s.id for s in discover("noxi", root)] == ["noxi/002", "noxi/004"]


def test_a_session_folder_as_root_is_still_that_session(tmp_path):
    folder = layout_c_session(tmp_path, "Paris_04", 4)
    assert [s.id for s in discover("noxi", folder)] == ["noxi/004"]


@pytest.mark.parametrize("text", ["English\n", "English", "label\nEnglish\n", "0;600;English;1\n"])
def test_language_annotation_with_a_bare_name(tmp_path, text):
    folder = layout_b_session(tmp_path, "noxi", "train", 2, None)
    (folder / "language.annotation.csv").write_text(text)
    (session,) = discover("noxi", tmp_path)
    assert session.language == "en"


def test_a_metadata_sheet_that_is_no_spreadsheet_is_a_note(tmp_path):
    layout_c_session(tmp_path, "Paris_04", 4)
    (tmp_path / "NoXi_MetaData.xlsx").write_bytes(b"PK\x03\x04 not really a zip")
    (session,) = discover("noxi", tmp_path)
    assert any("NoXi_MetaData.xlsx: not a readable spreadsheet" in n for n in session.notes)


# --- fuzzing the readers ----------------------------------------------------------------


def assert_sane(annotation: Annotation) -> None:
    """Parsed rows have finite, plausible, ordered times (scores may be NaN)."""
    if annotation.type is SchemeType.CONTINUOUS:
        assert annotation.sr and math.isfinite(annotation.sr) and annotation.sr > 0
        return
    for row in annotation.rows:
        assert math.isfinite(row.start) and math.isfinite(row.end)
        assert row.start <= row.end and abs(row.end) <= MAX_PLAUSIBLE_TIME_S


def read_or_reject(read, path) -> None:
    try:
        annotation = read(path)
    except AnnotationFormatError:
        return
    assert_sane(annotation)


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["NaN", "-nan(ind)", "1.#INF", "banana", "", "1e300", "0,5", "-0"]),
    st.integers(-5, 5).map(str),
)
ascii_lines = st.lists(
    st.lists(st.one_of(numbers, st.text(max_size=5)), min_size=0, max_size=5).map(";".join),
    max_size=6,
).map("\n".join)


@FUZZ
@given(text=ascii_lines, kind=st.sampled_from(list(SchemeType)))
def test_fuzz_nova_ascii(tmp_path, text, kind):
    path = nova_header(tmp_path / "fuzz.expert.x.annotation", kind=kind.value)
    if kind is SchemeType.CONTINUOUS:
        path.write_text(path.read_text().replace('type="CONTINUOUS"', 'type="CONTINUOUS" sr="25"'))
    data_path(path).write_text(text, encoding="utf-8", errors="surrogatepass")
    read_or_reject(read_annotation, path)


binary_rows = st.lists(
    st.tuples(st.floats(width=64), st.floats(width=64), st.integers(-(2**31), 2**31 - 1)),
    max_size=5,
)


@FUZZ
@given(rows=binary_rows, tail=st.binary(max_size=30), kind=st.sampled_from(list(SchemeType)))
def test_fuzz_nova_binary(tmp_path, rows, tail, kind):
    path = nova_header(tmp_path / "fuzz.expert.x.annotation", "BINARY", kind.value, len(rows))
    if kind is SchemeType.CONTINUOUS:
        path.write_text(path.read_text().replace('type="CONTINUOUS"', 'type="CONTINUOUS" sr="25"'))
    packed = b"".join(struct.pack("<ddif", s, e, i, 1.0) for s, e, i in rows)
    data_path(path).write_bytes(packed + tail)
    read_or_reject(read_annotation, path)


@FUZZ
@given(data=st.binary(max_size=200))
def test_fuzz_nova_header_bytes(tmp_path, data):
    path = tmp_path / "fuzz.expert.x.annotation"
    path.write_bytes(data)
    data_path(path).write_bytes(b"0;1;0;1\n")
    read_or_reject(read_annotation, path)


attribute = st.one_of(numbers, st.sampled_from(["ASCII", "BINARY", "DISCRETE", "FREE"]))


@FUZZ
@given(
    ftype=attribute, kind=st.sampled_from(["DISCRETE", "FREE", "CONTINUOUS", "x"]),
    size=attribute, sr=attribute, item_id=attribute,
)  # fmt: skip
def test_fuzz_nova_header_attributes(tmp_path, ftype, kind, size, sr, item_id):
    path = tmp_path / "fuzz.expert.x.annotation"
    header = (
        f'<annotation><info ftype="{ftype}" size="{size}"/><scheme name="s" type="{kind}" '
        f'sr="{sr}" min="{sr}"><item name="VOICE" id="{item_id}"/></scheme></annotation>'
    )
    path.write_text(header, encoding="utf-8", errors="surrogatepass")
    data_path(path).write_bytes(struct.pack("<ddif", 0.0, 1.0, 0, 1.0))
    read_or_reject(read_annotation, path)


@FUZZ
@given(text=ascii_lines, data=st.binary(max_size=60))
def test_fuzz_csv_readers(tmp_path, text, data):
    path = tmp_path / "expert.audio.transcript.annotation.csv"
    for content in (text.encode("utf-8", "surrogatepass"), data):
        path.write_bytes(content)
        read_or_reject(read_nova_csv, path)
        read_or_reject(read_transcript, path)


@FUZZ
@given(text=ascii_lines.map(lambda t: t.replace(";", " ")))
def test_fuzz_vad_txt(tmp_path, text):
    path = tmp_path / "vad_expert.txt"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        rows = read_vad_txt(path)
    except AnnotationFormatError:
        return
    assert all(math.isfinite(r.start) and r.start <= r.end for r in rows)
