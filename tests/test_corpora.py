"""Corpus adapters on generated trees of layouts A, B, C, mixes, NoXi+J and manifests."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml
from trees import (
    layout_a_session,
    layout_b_session,
    layout_c_session,
    write_metadata,
    write_tiny_video,
    write_wav,
)

from vapdata.corpora import ManifestError, discover
from vapdata.corpora.languages import normalise_language, read_language_table, session_key
from vapdata.corpora.noxi import NOXI_SITES, corpus_of_number, site_of_number


def by_id(sessions):
    return {s.id: s for s in sessions}


def test_layout_a_real_naming_roles_media_annotations_language(tmp_path):
    layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    layout_a_session(tmp_path, "079_unknown-date_Augsburg", 79, missing=("novice.video",))
    write_metadata(tmp_path, {1: "French", 79: "Arabic"})
    sessions = by_id(discover("noxi", tmp_path))
    assert list(sessions) == ["noxi/001", "noxi/079"]
    s = sessions["noxi/001"]
    assert (s.layout, s.original_name, s.site, s.language) == (
        "A",
        "001_2016-03-17_Paris",
        "Paris",
        "fr",
    )
    assert [sp.role for sp in s.speakers] == ["expert", "novice"]
    assert s.speakers[0].audio.name == "expert.audio.wav"
    assert s.speakers[0].video.name == "expert.video.mp4"  # not the [crop] variant
    assert [p.name for p in s.speakers[1].annotations["voiceactivity"]] == [
        "voiceactivity.novice.gold.annotation"
    ]
    assert s.speakers[0].features[0].name == "expert.face.stream~"
    aug = sessions["noxi/079"]
    assert aug.language == "ar" and aug.site == "Augsburg"  # site is not language
    assert aug.speakers[1].video is None and aug.problems == []


def test_language_from_csv_metadata_and_unknown_values(tmp_path):
    layout_a_session(tmp_path / "db", "026_2016-04-06_Nottingham", 26)
    layout_a_session(tmp_path / "db", "027_2016-04-06_Nottingham", 27)
    layout_a_session(tmp_path / "db", "028_2016-04-06_Nottingham", 28)
    write_metadata(tmp_path, {26: "Spanish", 27: "Klingon"}, kind="csv")
    sessions = by_id(discover("noxi", tmp_path))
    assert sessions["noxi/026"].language == "es"
    assert sessions["noxi/027"].language is None
    assert any("'Klingon' not recognised" in n for n in sessions["noxi/027"].notes)
    assert sessions["noxi/028"].language is None
    assert any("language unknown" in n for n in sessions["noxi/028"].notes)


def test_layout_b_features_only_and_release_split(tmp_path):
    layout_b_session(tmp_path, "noxi", "train", 2, "English")
    layout_b_session(tmp_path, "noxi", "test-base", 30, None, with_audio=False)
    sessions = by_id(discover("noxi", tmp_path))
    ok, feats = sessions["noxi/002"], sessions["noxi/030"]
    assert ok.layout == "B" and ok.release_split == "train" and ok.language == "en"
    assert ok.site == "Paris"  # from the public numbering, not used as language
    assert ok.speakers[0].transcript.name == "expert.audio.transcript.annotation.csv"
    assert "engagement" in ok.speakers[0].annotations
    assert feats.release_split == "test-base" and feats.language is None
    assert len(feats.speakers[0].features) == 2
    assert feats.problems == [
        "no audio for expert (features only)",
        "no audio for novice (features only)",
    ]


def test_noxij_layouts_and_separation_from_noxi(tmp_path):
    layout_a_session(tmp_path, "085_2022-05-10_Nara", 85, rate=16000)
    layout_b_session(tmp_path / "mm", "noxij", "val", 120, "Chinese")
    layout_c_session(tmp_path / "c", "Nara_22", 22)
    layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    write_metadata(tmp_path, {85: "Japanese", 1: "French"})
    noxij = by_id(discover("noxij", tmp_path))
    assert list(noxij) == ["noxij/085", "noxij/120", "noxij/Nara_22"]
    assert noxij["noxij/085"].language == "ja" and noxij["noxij/120"].language == "zh"
    assert noxij["noxij/Nara_22"].speakers[0].vad_txt.name == "vad_expert.txt"
    assert list(by_id(discover("noxi", tmp_path))) == ["noxi/001"]


def test_layout_c_and_mixed_tree_merge_the_same_session(tmp_path):
    layout_a_session(tmp_path / "nova", "026_2016-04-06_Nottingham", 26, missing=("expert.audio",))
    layout_c_session(tmp_path / "third", "Nottingham_01", 26)
    layout_c_session(tmp_path / "third", "Augsburg_19", 84)
    write_metadata(tmp_path / "nova", {26: "English", 84: "German"})
    sessions = by_id(discover("noxi", tmp_path))
    merged = sessions["noxi/026"]
    assert merged.layout == "A+C" and merged.original_name == "026_2016-04-06_Nottingham"
    assert merged.speakers[0].audio.name == "audio_expert.wav"  # filled in from layout C
    assert merged.speakers[1].audio.name == "novice.audio.wav"  # layout A first
    assert merged.speakers[0].vad_txt is not None and merged.problems == []
    assert sessions["noxi/084"].original_name == "Augsburg_19"
    assert sessions["noxi/084"].language == "de"


def test_root_may_be_one_session_folder(tmp_path):
    folder = layout_a_session(tmp_path, "002_2016-03-17_Paris", 2)
    write_metadata(tmp_path, {2: "Italian"})
    (session,) = discover("noxi", folder)
    assert session.id == "noxi/002" and session.has_media
    assert session.language == "it"  # the sheet beside the session folder is used


def test_session_numbering_and_sites():
    assert corpus_of_number(84) == "noxi" and corpus_of_number(85) == "noxij"
    assert corpus_of_number(151) is None
    assert site_of_number(25) == "Paris" and site_of_number(26) == "Nottingham"
    assert site_of_number(90) is None


def test_public_session_list_matches_numbering(fixtures_dir, tmp_path):
    """manifests/noxi_sessions.csv and the fixture list agree with NOXI_SITES."""
    repo = Path(__file__).resolve().parents[1]
    ours = list(csv.DictReader((repo / "manifests" / "noxi_sessions.csv").open()))
    real = list(csv.DictReader((fixtures_dir / "noxi_sessions.csv").open()))
    assert [r["session_folder"] for r in ours] == [r["session_folder"] for r in real]
    for row in ours:
        assert site_of_number(int(row["session_id"])) == row["site"]
    # the real folder names are recognised as layout A
    for row in real[:3] + real[-3:]:
        (tmp_path / row["session_folder"]).mkdir()
    assert len(discover("noxi", tmp_path)) == 6
    assert sum(last - first + 1 for first, last in NOXI_SITES.values()) == len(real)


def test_language_helpers(tmp_path):
    assert [normalise_language(x) for x in ("English", "fr", "en-GB", "Deutsch", "日本語", "", None)] == [
        "en", "fr", "en", "de", "ja", None, None,
    ]  # fmt: skip
    assert [session_key(x) for x in (1, "001", "026_2016-04-06_Nottingham", 7.0)] == [
        "001", "001", "026", "007",
    ]  # fmt: skip
    path = tmp_path / "m.csv"
    path.write_text("Session ID,LANGUAGE\n5,Italian\n")
    assert read_language_table(path) == {"005": "Italian"}
    path.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="session_id"):
        read_language_table(path)


def manifest_tree(tmp_path):
    for name in ("user.wav", "robot.wav"):
        write_wav(tmp_path / "haru_03" / name, 16000, "PCM_16")
    write_tiny_video(tmp_path / "haru_03" / "user.mp4")
    (tmp_path / "haru_03" / "vad_user.txt").write_text("u 0.1 0.5 [speech]\n")
    (tmp_path / "haru_03" / "vad_robot.txt").write_text("r 0.6 0.9 [speech]\n")


def test_csv_manifest_orders_speakers_and_notes_missing_files(tmp_path):
    manifest_tree(tmp_path)
    (tmp_path / "manifest.csv").write_text(
        "session,speaker,role,audio,video,va,transcript,language\n"
        "haru_03,B,robot,haru_03/robot.wav,haru_03/robot.mp4,haru_03/vad_robot.txt,,Japanese\n"
        "haru_03,A,user,haru_03/user.wav,haru_03/user.mp4,haru_03/vad_user.txt,,Japanese\n"
        "haru_04,A,user,haru_04/user.wav,,,,\n"
        "haru_04,B,robot,haru_04/robot.wav,,,,\n"
    )
    sessions = by_id(discover("edr", tmp_path))
    s = sessions["edr/haru_03"]
    assert [sp.role for sp in s.speakers] == ["user", "robot"]
    assert s.language == "ja" and s.layout == "manifest"
    assert s.speakers[0].vad_txt.name == "vad_user.txt" and s.speakers[1].video is None
    assert any("robot video listed but not found" in n for n in s.notes)
    assert sessions["edr/haru_04"].problems == ["no audio for user", "no audio for robot"]


@pytest.mark.parametrize("kind", ["yaml", "json"])
def test_structured_manifest(tmp_path, kind):
    manifest_tree(tmp_path)
    data = {
        "corpus": "dyadic",
        "sessions": [
            {"id": "haru_03", "language": "ja", "speakers": [
                {"role": "user", "audio": "haru_03/user.wav", "va": "haru_03/vad_user.txt"},
                {"role": "robot", "audio": "haru_03/robot.wav", "va": "haru_03/vad_robot.txt"},
            ]},
        ],
    }  # fmt: skip
    path = tmp_path / f"list.{kind}"
    path.write_text(yaml.safe_dump(data) if kind == "yaml" else json.dumps(data))
    (s,) = discover("dyadic", tmp_path, manifest=path)
    assert s.id == "dyadic/haru_03" and s.has_media and s.speakers[1].vad_txt is not None


def test_manifest_errors_are_clear(tmp_path):
    with pytest.raises(ManifestError, match="--manifest"):
        discover("edr", tmp_path)
    (tmp_path / "manifest.csv").write_text("session,audio\nx,a.wav\n")
    with pytest.raises(ManifestError, match=r"1 speaker rows \(line 2\)"):
        discover("edr", tmp_path)
    with pytest.raises(ValueError, match="unknown corpus"):
        discover("switchboard", tmp_path)
