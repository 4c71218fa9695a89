"""The synthetic corpus: real layouts, VAD-detectable speech, detectable faces, real-like
turn-taking statistics, visual cues that announce shifts and backchannels, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from vapdata.annotations.nova import read_annotation
from vapdata.cli import main
from vapdata.corpora import discover
from vapdata.events import extract_events, floor_transfer_offsets
from vapdata.faces.detectors import HaarDetector
from vapdata.media.video import TimelineStream, probe_video
from vapdata.synth import MANIFEST_FILE, generate_conversation, synthesize_corpus
from vapdata.synth.face import FaceRenderer, draw_look, face_tracks, write_video
from vapdata.va import session_va

FRAME_HZ = 50
SESSION_MINUTES = 1 / 3  # 20 s sessions keep the media tests fast


@pytest.fixture(scope="module")
def corpus_a(tmp_path_factory) -> Path:
    """Three 20 s sessions in layout A (the second at 30 fps, the last without one video)."""
    root = tmp_path_factory.mktemp("synth_a")
    synthesize_corpus(root, sessions=3, minutes=SESSION_MINUTES, layout="A", seed=1, progress=False)
    return root


@pytest.fixture(scope="module")
def manifest_a(corpus_a) -> dict:
    return json.loads((corpus_a / MANIFEST_FILE).read_text())


@pytest.fixture(scope="module")
def sessions_a(corpus_a):
    return discover("noxi", corpus_a)


# --- layout and files ----------------------------------------------------------------


def test_layout_a_is_read_by_the_noxi_adapter(corpus_a, sessions_a):
    assert [s.id for s in sessions_a] == ["noxi/001", "noxi/026", "noxi/066"]
    assert {s.original_name for s in sessions_a} == {
        "001_2016-03-17_Paris", "026_2016-05-10_Nottingham", "066_2016-07-04_Augsburg",
    }  # fmt: skip
    assert [s.language for s in sessions_a] == ["fr", "en", "de"]  # from NoXi_MetaData.xlsx
    assert (corpus_a / "NoXi_MetaData.xlsx").is_file()
    for session in sessions_a:
        assert session.layout == "A" and not session.problems
        for speaker in session.speakers:
            assert speaker.audio is not None
            assert set(speaker.annotations) == {"voiceactivity", "transcription"}
    # the last session misses exactly the novice video, as a real download may
    last = sessions_a[-1]
    assert last.speakers[0].video is not None and last.speakers[1].video is None
    assert all(sp.video is not None for s in sessions_a[:-1] for sp in s.speakers)


def test_audio_is_48k_24bit_and_video_rates_vary(sessions_a):
    for session in sessions_a:
        for speaker in session.speakers:
            info = sf.info(speaker.audio)
            assert (info.samplerate, info.subtype, info.channels) == (48000, "PCM_24", 1)
            assert info.frames == int(round(SESSION_MINUTES * 60 * 48000))
    rates = [probe_video(s.speakers[0].video).fps for s in sessions_a]
    assert [float(r) for r in rates] == [25.0, 30.0, 25.0]
    info = probe_video(sessions_a[1].speakers[0].video)
    assert (info.width, info.height) == (320, 240)


def test_annotations_hold_the_true_voice_activity(sessions_a, manifest_a):
    session = sessions_a[0]
    voice = read_annotation(session.speakers[0].annotations["voiceactivity"][0])
    assert voice.items == {0: "VOICE", 1: "BREATH"}
    assert voice.role == "expert" and voice.annotator == "synth"
    segments = voice.segments(["VOICE"])
    assert segments and all(0 <= a < b <= SESSION_MINUTES * 60 for a, b in segments)
    words = read_annotation(session.speakers[0].annotations["transcription"][0])
    assert words.type.value == "FREE" and all(str(r.label).strip() for r in words.rows)
    record = manifest_a["sessions"][0]
    assert record["folder"] == "001_2016-03-17_Paris" and record["fps"] == 25
    assert {c["kind"] for c in record["cues"]} <= {"precursor", "nod"}


@pytest.mark.parametrize(
    ("layout", "expected_source", "dropped"),
    [("B", "transcript", "media"), ("C", "vadtxt", "vad_novice.txt")],
)
def test_layouts_b_and_c(tmp_path, layout, expected_source, dropped):
    synthesize_corpus(tmp_path, sessions=3, minutes=0.1, layout=layout, seed=2, progress=False)
    sessions = discover("noxi", tmp_path)
    assert [s.id for s in sessions] == ["noxi/001", "noxi/026", "noxi/066"]
    assert all(s.layout == layout for s in sessions)
    complete, last = sessions[0], sessions[-1]
    assert session_va(complete).source.startswith(expected_source)
    if layout == "B":
        assert complete.release_split == "train" and complete.language == "fr"
        assert last.speakers[0].audio is None and last.problems  # features-only session
    else:
        assert complete.speakers[0].video is None  # layout C carries audio only
        assert last.speakers[1].vad_txt is None and last.speakers[0].vad_txt is not None


# --- the three measurable promises ---------------------------------------------------


def test_vad_on_synthetic_audio_agrees_with_ground_truth(sessions_a):
    for session in sessions_a[:2]:
        truth = session_va(session, source="nova")
        detected = session_va(session, source="vad")
        assert detected.source == "vad:webrtc"
        n = int(truth.duration_s * FRAME_HZ)
        a = truth.frames(FRAME_HZ, truth.duration_s)[:n]
        b = detected.frames(FRAME_HZ, truth.duration_s)[:n]
        agreement = (a == b).mean(axis=0)
        assert (agreement >= 0.9).all(), f"{session.id}: VAD agrees on only {agreement}"
        assert a.sum(axis=0).min() > 0  # both speakers talk


def test_default_face_detector_finds_the_face_in_98_percent_of_frames(sessions_a):
    detector = HaarDetector()  # the build's default detector and settings
    for session in sessions_a:
        for speaker in session.speakers:
            if speaker.video is None:
                continue
            frames = TimelineStream(speaker.video, fps=25, gray=True)
            hits = [len(detector.detect(f)) > 0 for i, (_, f) in enumerate(frames) if i % 6 == 0]
            assert len(hits) >= 80
            assert np.mean(hits) >= 0.98, f"{speaker.video}: faces in {np.mean(hits):.1%}"


def _rates_per_talk_minute(va: np.ndarray) -> np.ndarray:
    events = extract_events(va, FRAME_HZ)
    talk_minutes = va.any(axis=1).sum() / FRAME_HZ / 60
    return np.array([len(events[k]) for k in ("shift", "hold", "backchannel")]) / talk_minutes


def test_event_rates_are_in_the_range_of_real_noxi(noxi_va_dir):
    real = np.array([
        _rates_per_talk_minute(np.load(path)["va"])
        for path in sorted(noxi_va_dir.glob("*/reference_labels.npz"))
    ])  # fmt: skip
    assert len(real) >= 5
    synthetic = [
        generate_conversation(600, np.random.default_rng(s)).va_frames(FRAME_HZ) for s in range(4)
    ]
    pooled = _rates_per_talk_minute(np.concatenate(synthetic))
    low, high = real.min(axis=0), real.max(axis=0)
    assert ((pooled >= low) & (pooled <= high)).all(), f"synthetic {pooled}, real {low}..{high}"
    offsets = np.concatenate([floor_transfer_offsets(va, FRAME_HZ) for va in synthetic])
    assert 0.05 <= np.median(offsets) <= 0.35  # floor-transfer offsets centred near 200 ms
    assert 0.1 <= np.mean(offsets < 0) <= 0.5  # some shifts overlap


# --- visual cues ------------------------------------------------------------------------


def test_cues_precede_shifts_and_backchannels_but_not_holds():
    conv = generate_conversation(180, np.random.default_rng(3))
    fps = 25
    tracks = [face_tracks(conv, s, fps, np.random.default_rng(s)) for s in (0, 1)]
    shifts = [t for t in conv.transitions if t.kind == "shift"]
    holds = [t for t in conv.transitions if t.kind == "hold"]
    assert len(shifts) >= 5 and len(holds) >= 10
    for t in shifts:  # the incoming speaker is visibly preparing just before speaking
        onset = int((t.time + t.offset_s - 0.1) * fps)
        assert tracks[t.to_speaker].lift[onset] > 0.5
    for t in holds:  # nobody shows a precursor during a pause within a turn
        pause = slice(int(t.time * fps) + 1, int((t.time + t.offset_s) * fps))
        assert tracks[0].lift[pause].max() == 0 and tracks[1].lift[pause].max() == 0
    backchannels = [u for u in conv.utterances if u.kind == "backchannel"]
    assert backchannels
    for u in backchannels:
        assert tracks[u.speaker].nod[int((u.start - 0.1) * fps)] > 0.2


def test_precursor_is_visible_in_the_decoded_video(tmp_path):
    """The listener's face changes before a shift, but not during a pause within a turn."""
    fps, conv = 25, generate_conversation(120, np.random.default_rng(5))
    videos = []
    for speaker in (0, 1):
        tracks = face_tracks(conv, speaker, fps, np.random.default_rng(speaker))
        path = write_video(
            tmp_path / f"{speaker}.mp4",
            FaceRenderer(draw_look(np.random.default_rng(9)), 160, 120).frames(tracks),
            fps,
            160,
            120,
        )
        videos.append(np.stack([f for _, f in TimelineStream(path, fps=fps, gray=True)]))

    def change(speaker: int, probe_s: float, reference_s: float) -> float:
        a, b = videos[speaker][int(probe_s * fps)], videos[speaker][int(reference_s * fps)]
        return float(np.abs(a.astype(np.int16) - b).mean())

    shift_change, hold_change = [], []
    for t in (t for t in conv.transitions if t.time > 1.0):
        onset = t.time + t.offset_s
        if t.kind == "shift":
            shift_change.append(change(t.to_speaker, onset - 0.05, min(t.time, onset) - 0.8))
        else:
            hold_change.append(change(1 - t.from_speaker, onset - 0.05, t.time - 0.8))
    assert len(shift_change) >= 3 and len(hold_change) >= 5
    assert np.median(shift_change) > 2 * np.median(hold_change)


# --- determinism and CLI ------------------------------------------------------------------


def _digests(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*")) if p.is_file()
    }  # fmt: skip


def test_same_seed_same_bytes_other_seed_other_audio(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        synthesize_corpus(tmp_path / name, sessions=1, minutes=0.1, seed=seed, progress=False)
    a, b, c = (_digests(tmp_path / n) for n in "abc")
    assert a == b
    audio = "001_2016-03-17_Paris/expert.audio.wav"
    assert a[audio] != c[audio]


def test_synth_command(tmp_path, capsys):
    out = tmp_path / "corpus"
    assert main(["synth", "--out", str(out), "--sessions", "2", "--minutes", "0.1",
                 "--layout", "C", "--complete"]) == 0  # fmt: skip
    assert "wrote 2 synthetic sessions" in capsys.readouterr().out
    assert (out / "Nottingham_01" / "vad_novice.txt").is_file()  # --complete: nothing dropped
    assert main(["synth", "--out", str(out)]) == 2  # refuses a non-empty folder
    assert "not empty" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "x"), "--sessions", "85"]) == 2
    assert "1 to 84 sessions" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # validated before anything is created
