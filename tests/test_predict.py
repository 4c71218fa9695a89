"""`vapmodel predict`: recordings, manifests and shards through the streaming path, tables, moments."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import soxr
import torch
from helpers import write_synth_recording, write_test_shards, write_tiny_run

from vapdata.constants import SAMPLE_RATE, SAMPLES_PER_FRAME
from vapdata.faces.pipeline import crop_video_faces
from vapdata.shards import iter_shard_chunks
from vapmodel.cli import main
from vapmodel.objective import p_now_p_future
from vapmodel.predict import (
    COLUMNS,
    PredictionTable,
    audio_frames,
    manifest_source,
    predict_source,
    read_table,
    recording_source,
    shard_source,
    write_table,
)
from vapmodel.predicted_events import predicted_moments, run_thresholds
from vapmodel.stream import StreamingPredictor

TINY = ["model.context_limit_s=1.0", "data.context_s=2.0", "eval.step_s=0.4"]
N_FRAMES = 120
TRACKER = {"detector": "haar", "crop": "talknet"}  # the build config the run's shards would have


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_run(tmp_path_factory.mktemp("run"), TINY, build_config=TRACKER)


@pytest.fixture(scope="module")
def predictor(run_dir: Path) -> StreamingPredictor:
    return StreamingPredictor.from_run(run_dir)


@pytest.fixture(scope="module")
def session_audio() -> np.ndarray:
    """(2, N) 16-bit-exact speech-like noise bursts, a different pattern per speaker."""
    rng = np.random.default_rng(1)
    n = N_FRAMES * SAMPLES_PER_FRAME
    envelope = np.stack([np.sin(np.linspace(0, 9, n)) > 0, np.cos(np.linspace(0, 7, n)) > 0.3])
    audio = rng.normal(0, 0.1, (2, n)) * (0.1 + envelope)
    return np.round(np.clip(audio, -1, 1) * 32767) / 32768


@pytest.fixture(scope="module")
def wav_files(tmp_path_factory: pytest.TempPathFactory, session_audio: np.ndarray) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("wav")
    files = {"stereo": folder / "stereo.wav", "a": folder / "a.wav", "b": folder / "b.wav"}
    sf.write(files["stereo"], session_audio.T, SAMPLE_RATE, subtype="PCM_16")
    sf.write(files["a"], session_audio[0], SAMPLE_RATE, subtype="PCM_16")
    sf.write(files["b"], session_audio[1], SAMPLE_RATE, subtype="PCM_16")
    return files


@pytest.fixture(scope="module")
def stereo_table(predictor: StreamingPredictor, wav_files: dict[str, Path]) -> PredictionTable:
    return predict_source(predictor, recording_source([wav_files["stereo"]]), progress=False)


def test_audio_frames_cut_blocks_of_any_size_into_frames() -> None:
    rng = np.random.default_rng(0)
    signal = rng.uniform(-1, 1, (2, 5 * SAMPLES_PER_FRAME + 100)).astype(np.float32)

    def blocks(channel: int, sizes: list[int]):
        edges = np.cumsum([0, *sizes])
        return iter([signal[channel, lo:hi] for lo, hi in zip(edges[:-1], edges[1:])])

    frames = list(audio_frames([blocks(0, [7, 1000, 2293]), blocks(1, [3300])], 6))
    assert len(frames) == 6 and all(f.shape == (2, SAMPLES_PER_FRAME) for f in frames)
    joined = np.concatenate(frames, axis=1)
    np.testing.assert_array_equal(joined[0, :3300], signal[0, :3300])
    np.testing.assert_array_equal(joined[1, :3300], signal[1, :3300])
    assert not joined[:, 3300:].any()  # past the end of the streams: zeros


def test_a_recording_is_predicted_frame_by_frame_like_one_whole_session_pass(
    predictor: StreamingPredictor, stereo_table: PredictionTable, session_audio: np.ndarray
) -> None:
    table = stereo_table
    assert len(table) == N_FRAMES
    with torch.no_grad():
        whole = predictor.model.predict(torch.from_numpy(session_audio.astype(np.float32))[None],
                                        torch.full((1, 2, N_FRAMES, 112, 112), 128, dtype=torch.uint8))  # fmt: skip
    p_now, p_future = p_now_p_future(whole.vap_logits[0].softmax(-1))
    np.testing.assert_allclose(table.p_now, p_now.numpy(), atol=1e-4)
    np.testing.assert_allclose(table.p_future, p_future.numpy(), atol=1e-4)
    np.testing.assert_allclose(table.va, whole.va_logits[0].sigmoid().numpy(), atol=1e-4)
    assert not table.face.any()


def test_any_sample_rate_is_resampled_to_the_model_rate(
    predictor: StreamingPredictor, stereo_table: PredictionTable, session_audio: np.ndarray, tmp_path: Path
) -> None:

    high = soxr.resample(session_audio.T, SAMPLE_RATE, 44100)
    sf.write(tmp_path / "44k.wav", high, 44100, subtype="FLOAT")
    source = recording_source([tmp_path / "44k.wav"])
    assert source.n_frames == N_FRAMES
    resampled = predict_source(predictor, source, progress=False)
    np.testing.assert_allclose(resampled.p_now, stereo_table.p_now, atol=0.02)


def test_a_manifest_session_with_one_file_per_speaker_equals_the_stereo_file(
    predictor: StreamingPredictor, stereo_table: PredictionTable, wav_files: dict[str, Path], tmp_path: Path
) -> None:
    manifest = tmp_path / "manifest.csv"
    manifest.write_text(
        "session,speaker,role,audio,language\n"
        f"s1,A,user,{wav_files['a']},en\ns1,B,robot,{wav_files['b']},en\n"
        f"s2,A,user,{wav_files['b']},en\ns2,B,robot,{wav_files['a']},en\n"
    )
    with pytest.raises(ValueError, match="pick one session with --session"):
        manifest_source(manifest)
    table = predict_source(predictor, manifest_source(manifest, "s1"), progress=False)
    np.testing.assert_array_equal(table.p_future, stereo_table.p_future)
    np.testing.assert_array_equal(table.va, stereo_table.va)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_synth_recording(tmp_path_factory.mktemp("synth"))


def test_videos_are_tracked_live_giving_the_builds_causal_crops(
    predictor: StreamingPredictor, recording: dict[str, Path]
) -> None:

    source = recording_source([recording["audio_a"], recording["audio_b"]], [recording["video_a"], recording["video_b"]])
    assert source.n_frames == 150
    table = predict_source(predictor, source, progress=False)
    assert table.face.mean() > 0.9  # the drawn faces are found
    faces = [list(crop_video_faces(recording[f"video_{k}"], n_frames=150, **TRACKER)) for k in "ab"]
    crops = np.stack([[f.crop for f in speaker] for speaker in faces], axis=1)  # (150, 2, 112, 112)
    masks = np.array([[f.present for f in speaker] for speaker in faces]).T
    audio = recording_source([recording["audio_a"], recording["audio_b"]])
    predictor.reset()
    built = [predictor.step(frame.audio, crops[i], masks[i]) for i, frame in enumerate(audio.frames)]
    np.testing.assert_array_equal(table.face, masks)
    np.testing.assert_allclose(table.p_now, np.stack([b.p_now for b in built]), atol=1e-6)


def test_videos_without_a_tracker_setting_are_a_one_line_error(recording, tmp_path, capsys) -> None:
    run = write_tiny_run(tmp_path / "run", TINY)  # no build config anywhere
    args = ["predict", "--checkpoint", str(run), "--audio", str(recording["audio_a"]), str(recording["audio_b"]),
            "--video", str(recording["video_a"]), str(recording["video_b"]), "--out", str(tmp_path / "p.csv")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "build_config.json" in err and len(err.splitlines()) == 1


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("shards")
    write_test_shards(folder, {"synth/s1": (260, "en")})  # 8 s chunks overlapping by 4 s
    return folder


def test_a_built_session_gives_every_frame_once_with_its_stored_crops(shards: Path) -> None:
    source = shard_source(shards, "synth/s1")
    frames = list(source.frames)
    assert len(frames) == source.n_frames == 260
    chunks = list(iter_shard_chunks(sorted(shards.glob("*.tar"))))
    last = chunks[-1]
    frame = frames[last.start_frame + 3]
    np.testing.assert_array_equal(frame.audio, last.audio[:, 3 * SAMPLES_PER_FRAME : 4 * SAMPLES_PER_FRAME])
    np.testing.assert_array_equal(frame.faces, last.faces[:, 3])
    np.testing.assert_array_equal(frame.mask, last.mask[3])


def test_the_command_writes_table_events_and_timeline(run_dir: Path, shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "out" / "pred.parquet"
    code = main(["predict", "--checkpoint", str(run_dir), "--shards", str(shards), "--session", "synth/s1",
                 "--out", str(out), "--events", str(tmp_path / "events.json"), "--png", str(tmp_path / "t.png"),
                 "--no-progress"])  # fmt: skip
    assert code == 0
    table = read_table(out)
    assert len(table) == 260 and table.frame_hz == 25
    assert table.face[:, 0].all() and not table.face[:, 1].any()  # the test shards: A has a face, B none
    report = json.loads((tmp_path / "events.json").read_text())
    assert report["thresholds_from"].startswith("fixed 0.5") and set(report["counts"]) >= {"shift", "hold"}
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_csv_and_parquet_hold_the_same_table(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    table = PredictionTable(25, *(rng.random((30, 2)).astype(np.float32) for _ in range(3)), rng.random((30, 2)) > 0.5)
    for name in ("t.csv", "t.parquet"):
        write_table(table, tmp_path / name)
        back = read_table(tmp_path / name)
        np.testing.assert_array_equal(back.p_future, table.p_future)
        np.testing.assert_array_equal(back.face, table.face)
    assert list(table.columns()) == list(COLUMNS)
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == ",".join(COLUMNS)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--audio", "{a}"], "a.wav has 1 channel(s): a single --audio file must be stereo"),
        (["--audio", "{a}", "{b}", "--out", "{tmp}/x.txt"], "x.txt: the output table must end in .parquet or .csv"),
        (["--shards", "{shards}"], "needs --session ID"),
        (["--shards", "{shards}", "--session", "nope/1"], "'nope/1' is not in"),
        (["--video", "{a}", "{b}"], "--video goes with --audio"),
        (["--audio", "{tmp}/not_audio.wav"], "not_audio.wav: cannot read it as audio"),
    ],
)
def test_bad_inputs_are_one_line_errors_naming_the_file(
    run_dir, shards, wav_files, tmp_path, capsys, extra, message
) -> None:
    (tmp_path / "not_audio.wav").write_text("hello")
    values = {"a": wav_files["a"], "b": wav_files["b"], "shards": shards, "tmp": tmp_path}
    args = [arg.format(**values) for arg in extra]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "p.csv")]
    assert main(["predict", "--checkpoint", str(run_dir), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_folder_that_is_not_a_run_is_a_one_line_error(wav_files, tmp_path, capsys) -> None:
    assert main(["predict", "--checkpoint", str(tmp_path), "--audio", str(wav_files["stereo"]),
                 "--out", str(tmp_path / "p.csv")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert "not a finished run directory" in err and len(err.splitlines()) == 1


# --- predicted moments ------------------------------------------------------------------


def dialogue_table() -> PredictionTable:
    """A talks 0–4 s, silence 4–4.8 s, B talks 4.8–8 s, silence 8–8.8 s, B again 8.8–10 s.

    p_now of B rises in the first silence (a shift) but not in the second (B holds);
    B's p_future is high from 3 s on while A still talks (a predicted shift); A's p_now
    is high for 6.0–6.4 s while B talks (a backchannel fits there).
    """
    n = 250
    va = np.full((n, 2), 0.05, np.float32)
    va[0:100, 0] = 0.9
    va[120:200, 1] = 0.9
    va[220:250, 1] = 0.9
    p_now = np.full((n, 2), 0.2, np.float32)
    p_now[100:120, 1] = 0.8
    p_now[150:160, 0] = 0.7
    p_future = np.full((n, 2), 0.3, np.float32)
    p_future[75:100, 1] = 0.9
    p_future[120:125, 1] = 0.8
    return PredictionTable(25, p_now, p_future, va, np.ones((n, 2), bool))


def test_moments_follow_the_documented_rules() -> None:
    thresholds = {"shift_hold": 0.5, "short_long": 0.5, "shift_prediction": 0.6, "backchannel_prediction": 0.6}
    moments = {(m.kind, m.start, m.speaker) for m in predicted_moments(dialogue_table(), thresholds)}
    assert moments == {
        ("pred_shift", 75, 1),  # B's p_future >= 0.6 while A talks alone
        ("shift", 100, 1),  # after 0.2 s of silence B's p_now is 0.8
        ("long", 120, 1),  # B starts alone with p_future 0.8
        ("pred_backchannel", 150, 0),  # A's p_now 0.7 while B talks alone
        ("hold", 200, 1),  # B's pause: A's p_now 0.2 < 0.5, B keeps the turn
    }


def test_moment_thresholds_come_from_the_runs_evaluation(tmp_path: Path) -> None:
    assert run_thresholds(tmp_path)[0] == dict.fromkeys(("shift_hold", "short_long", "shift_prediction", "backchannel_prediction"), 0.5)
    tuned = {"shift_hold": 0.5, "short_long": 0.3, "shift_prediction": 0.4, "backchannel_prediction": 0.2}
    tuned_on = {"shards": "/data/shards", "split": "val", "sessions": ["noxi/001"]}
    (tmp_path / "eval_test.json").write_text(json.dumps({"meta": {"thresholds": tuned, "tuned_on": tuned_on}}))
    thresholds, source = run_thresholds(tmp_path)
    assert thresholds == tuned and "eval_test.json (tuned on val)" in source
    moments = predicted_moments(dialogue_table(), thresholds)
    assert sum(m.kind == "pred_backchannel" for m in moments) > 1  # 0.2 lets A's baseline p_now through
