"""`vapdata export lhotse`: built shards as a lhotse RecordingSet + SupervisionSet with faces referenced."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from helpers import write_test_shards

from vapdata.cli import main
from vapdata.index import read_index, write_index
from vapdata.shards import iter_session_frames

lhotse = pytest.importorskip("lhotse")

SESSIONS = {"noxi/001": (260, "fr"), "edr/x1": (130, "ja")}  # 260 frames: chunks overlap


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lhotse")
    shards = root / "shards"
    write_test_shards(shards, SESSIONS)
    roles = {"noxi/001": ["expert", "novice"]}  # the EDR session keeps the speaker keys a, b
    write_index(shards, [dataclasses.replace(e, roles=roles.get(e.id, [])) for e in read_index(shards)])
    assert main(["export", "lhotse", "--shards", str(shards), "--out", str(root / "M"), "--no-progress"]) == 0
    return shards, root / "M"


def manifests(out: Path):
    return (lhotse.RecordingSet.from_file(out / "recordings.jsonl.gz").to_eager(),
            lhotse.SupervisionSet.from_file(out / "supervisions.jsonl.gz").to_eager())  # fmt: skip


def session_frames(shards: Path, session: str, audio_dtype: str = "int16") -> dict[str, np.ndarray]:
    """Every frame of a session once (chunks overlap): audio (2, S), faces (2, F, 112, 112), mask (F, 2)."""
    entry = next(e for e in read_index(shards) if e.id == session)
    audio, faces, mask = [], [], []
    for chunk, new in iter_session_frames([shards / s.name for s in entry.shards], entry.n_frames, audio_dtype):
        audio.append(chunk.audio[:, new.start * 640 :])
        faces.append(chunk.faces[:, new])
        mask.append(chunk.mask[new])
    return {"audio": np.concatenate(audio, 1), "faces": np.concatenate(faces, 1), "mask": np.concatenate(mask)}


def test_lhotse_accepts_the_export_and_speech_time_is_the_shards_va(exported) -> None:
    from lhotse.qa import validate_recordings_and_supervisions

    shards, out = exported
    recordings, supervisions = manifests(out)
    validate_recordings_and_supervisions(recordings, supervisions, read_data=True)
    assert sorted(r.id for r in recordings) == ["edr-x1", "noxi-001"]
    for entry in read_index(shards):
        slug = entry.id.replace("/", "-")
        for channel, key in enumerate("ab"):
            mine = [s for s in supervisions if s.recording_id == slug and s.channel == channel]
            va = entry.va_segments[key]
            assert len(mine) == len(va) > 0
            assert sum(s.duration for s in mine) == pytest.approx(sum(e - s for s, e in va), abs=1e-9)
            np.testing.assert_allclose(sorted((s.start, s.end) for s in mine), sorted(map(tuple, va)), atol=1e-9)
            role = (entry.roles or ["a", "b"])[channel]
            assert {(s.speaker, s.language, s.custom["corpus"], s.custom["role"]) for s in mine} == {
                (f"{slug}-{role}", entry.language, entry.corpus, role)}


def test_audio_loads_through_lhotse_as_the_shards_hold_it(exported) -> None:
    shards, out = exported
    recordings, _ = manifests(out)
    recording = recordings["noxi-001"]
    assert recording.sampling_rate == 16000 and recording.num_channels == 2
    stored = session_frames(shards, "noxi/001", "float32")["audio"]
    np.testing.assert_array_equal(recording.load_audio(), stored)  # 16-bit samples, losslessly
    assert recording.num_samples == 260 * 640
    part = recording.load_audio(channels=1, offset=2.0, duration=1.0)
    np.testing.assert_array_equal(part[0], stored[1, 32000:48000])


def test_face_crops_are_referenced_with_their_frame_rate(exported) -> None:
    from vapdata.shards.codecs import decode_faces

    shards, out = exported
    _, supervisions = manifests(out)
    stored = session_frames(shards, "noxi/001")
    for channel, role in enumerate(("expert", "novice")):
        supervision = next(s for s in supervisions if s.recording_id == "noxi-001" and s.channel == channel)
        faces = supervision.custom["faces"]
        assert faces["frame_rate"] == 25 and faces["num_frames"] == 260 and faces["path"].endswith(f"noxi-001.{role}.mp4")
        crops = decode_faces(Path(faces["path"]).read_bytes())
        assert crops.shape == (260, 112, 112)
        assert np.abs(crops.astype(int) - stored["faces"][channel]).mean() < 2  # re-encoded with the build's codec
        np.testing.assert_array_equal(np.load(faces["mask"]), stored["mask"][:, channel])


def test_a_second_export_reuses_the_media(exported, capsys) -> None:
    shards, out = exported
    before = {p: p.stat().st_mtime_ns for p in (out / "audio").iterdir()}
    assert main(["export", "lhotse", "--shards", str(shards), "--out", str(out), "--no-progress"]) == 0
    assert "media of 2 sessions already there" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (out / "audio").iterdir()} == before


def test_unknown_session_is_a_one_line_error(exported, capsys) -> None:
    shards, out = exported
    assert main(["export", "lhotse", "--shards", str(shards), "--out", str(out), "--session", "nope/1"]) == 2
    assert "has no session nope/1" in capsys.readouterr().err
