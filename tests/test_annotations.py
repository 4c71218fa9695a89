"""NOVA CSV exports, MultiMediate transcripts and layout C vad_*.txt files."""

from __future__ import annotations

import math

import pytest

from vapdata.annotations.csv import (
    read_label_csv,
    read_nova_csv,
    read_transcript,
    write_nova_csv,
)
from vapdata.annotations.nova import Annotation, SchemeType
from vapdata.annotations.vadtxt import read_vad_txt, speech_segments, write_vad_txt


@pytest.mark.parametrize("encoding", ["utf-8", "cp1252"])
def test_nova_csv_discrete_round_trip_keeps_names(tmp_path, encoding):
    ann = Annotation(
        "voiceactivity",
        "DISCRETE",
        items={0: "VOICE", 1: "BREATH"},
        rows=[(0.5, 1.0, 1, 1.0), (1.5, 2.25, 0, 0.5), (3.0, 3.5, 0, 1.0)],
    )
    path = tmp_path / "expert.voiceactivity.csv"
    write_nova_csv(path, ann, encoding=encoding)
    assert path.read_text().splitlines()[0] == "0.5;1;BREATH;1"
    back = read_nova_csv(path, type="DISCRETE", scheme="voiceactivity")
    assert [back.label_name(r.label) for r in back.rows] == ["BREATH", "VOICE", "VOICE"]
    assert back.segments(["VOICE"]) == [(1.5, 2.25), (3.0, 3.5)]


def test_nova_csv_free_with_header_and_windows_text(tmp_path):
    path = tmp_path / "transcription.csv"
    path.write_bytes(
        "start;stop;label;conf\r\n0.5;1.5;déjà vu;1\r\n2;3;a;b;0.5\r\n".encode("cp1252")
    )
    ann = read_nova_csv(path)
    assert ann.type is SchemeType.FREE
    assert [r.label for r in ann.rows] == ["déjà vu", "a;b"]
    assert ann.rows[1].conf == 0.5


def test_nova_csv_continuous_round_trip(tmp_path):
    ann = Annotation(
        "arousal", "CONTINUOUS", sr=25.0, rows=[(0.1, 1.0), (math.nan, 0.0), (0.3, 1.0)]
    )
    path = tmp_path / "arousal.csv"
    write_nova_csv(path, ann)
    back = read_nova_csv(path)
    assert back.type is SchemeType.CONTINUOUS and back.sr == 25.0
    values, _ = back.scores()
    assert values[0] == pytest.approx(0.1) and math.isnan(values[1])


def test_multimediate_transcript_and_language(tmp_path):
    path = tmp_path / "expert.audio.transcript.annotation.csv"
    path.write_text("1.25;2.5;hello there;0.9\n3.0;3.4;;0\n4.0;5.5;yes;1\n", encoding="utf-8")
    ann = read_transcript(path)
    assert ann.scheme == "transcript"
    assert ann.segments() == [(1.25, 2.5), (4.0, 5.5)]  # the empty text is not speech
    lang = tmp_path / "language.annotation.csv"
    lang.write_text("0.0;900.0;French;1.0\n")
    assert read_label_csv(lang) == "French"


def test_vad_txt_round_trip(tmp_path):
    path = tmp_path / "vad_expert.txt"
    segments = [(0.5, 1.25), (2.0, 3.5)]
    write_vad_txt(path, segments, "audio_expert", duration_s=5.0)
    rows = read_vad_txt(path)
    assert [r.label for r in rows] == ["silence", "speech", "silence", "speech", "silence"]
    assert speech_segments(path) == segments
    path.write_text("x 0.1 0.2\nx 0.3 0.4 [silence]\n")
    assert speech_segments(path) == [(0.1, 0.2)]
    path.write_text("x 0.1\n")
    with pytest.raises(ValueError, match="vad_expert.txt:1"):
        read_vad_txt(path)


def test_real_vad_files_parse(noxi_va_dir):
    for path in sorted(noxi_va_dir.glob("*/vad_*.txt")):
        rows = read_vad_txt(path)
        assert rows and {r.label for r in rows} <= {"speech", "silence"}
        speech = speech_segments(path)
        assert all(0 <= s < e for s, e in speech)
        assert rows[0].name == "audio_" + path.stem.split("_")[1]
