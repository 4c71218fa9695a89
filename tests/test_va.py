"""VA from every source matches what was written; hygiene; cross-talk guard; frames."""

from __future__ import annotations

import numpy as np
import pytest
from trees import (
    layout_a_session,
    layout_b_session,
    layout_c_session,
    segments_for,
    voiceactivity,
    write_wav,
)

from vapdata.annotations.nova import write_annotation
from vapdata.annotations.vadtxt import read_vad_txt
from vapdata.annotations.validate import AnnotationFormatError
from vapdata.corpora import discover
from vapdata.va import (
    FrameActivity,
    SegmentHygiene,
    VadSettings,
    VASourceError,
    available_sources,
    clean_segments,
    crosstalk_guard,
    detect_speech,
    flags_to_segments,
    segments_to_va,
    session_va,
)

RAW = SegmentHygiene(min_gap_s=0.0, min_speech_s=0.0)


def approx_tracks(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.array(g), np.array(w), atol=1e-6)


@pytest.mark.parametrize("binary", [False, True])
def test_nova_voiceactivity_excludes_breath(tmp_path, binary):
    layout_a_session(tmp_path, "001_2016-03-17_Paris", 1, binary=binary)
    (session,) = discover("noxi", tmp_path)
    va = session_va(session)
    assert va.source == "nova:voiceactivity:gold"
    approx_tracks(va.segments, segments_for(1))
    assert va.duration_s == pytest.approx(1.2)
    expected = segments_to_va(segments_for(1), 1.2, 25)
    assert np.array_equal(va.frames(25), expected)
    assert va.to_json()["a"][0] == pytest.approx(list(segments_for(1)[0][0]))


def test_named_scheme_and_annotator(tmp_path):
    layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    (session,) = discover("noxi", tmp_path)
    with pytest.raises(VASourceError, match="'nova' is not available"):
        session_va(session, source="nova", scheme="transcription")
    with pytest.raises(VASourceError):
        session_va(session, source="nova", annotator="nobody")
    assert session_va(session, scheme="transcription").source == "vad:webrtc"  # falls through


def test_transcript_source_layout_b(tmp_path):
    layout_b_session(tmp_path, "noxi", "train", 2, "French", with_audio=False)
    (session,) = discover("noxi", tmp_path)
    va = session_va(session)
    assert va.source == "transcript" and va.duration_s is None
    approx_tracks(va.segments, segments_for(2))


def test_vadtxt_source_layout_c_and_auto_order(tmp_path):
    layout_c_session(tmp_path / "c", "Paris_03", 3)
    (session,) = discover("noxi", tmp_path)
    assert available_sources(session) == ["vadtxt", "vad"]
    va = session_va(session)
    assert va.source == "vadtxt"
    approx_tracks(va.segments, segments_for(3))
    layout_a_session(tmp_path / "a", "003_2016-03-17_Paris", 3)
    (merged,) = discover("noxi", tmp_path)
    assert available_sources(merged)[0] == "nova" and session_va(merged).source.startswith("nova")


def test_real_vad_txt_frames_equal_the_reference(noxi_va_dir):
    """The fixture's reference VA was made from the same files with the same rule."""
    sessions = discover("noxi", noxi_va_dir) + discover("noxij", noxi_va_dir)
    assert len(sessions) == 12
    for session in sessions[:3]:
        va = session_va(session, hygiene=RAW)
        assert va.source == "vadtxt"
        ref = np.load(noxi_va_dir / session.original_name / "reference_labels.npz")["va"]
        rows = [r for sp in session.speakers for r in read_vad_txt(sp.vad_txt)]
        duration = max(r.end for r in rows)  # silence rows included, as the reference did
        assert np.array_equal(va.frames(50, duration), ref)


def test_audio_vad_finds_the_written_speech(tmp_path):
    layout_c_session(tmp_path, "Paris_04", 4)
    (session,) = discover("noxi", tmp_path)
    va = session_va(session, source="vad", vad=VadSettings(mode=1))
    assert va.source == "vad:webrtc"
    got = va.frames(25, 1.2)
    want = segments_to_va(segments_for(4), 1.2, 25)
    assert (got == want).mean() >= 0.75
    for track, written in zip(va.segments, segments_for(4)):
        for start, end in written:
            assert any(s < end and e > start for s, e in track)


def test_crosstalk_guard_drops_partner_leakage(tmp_path):
    a_speech, b_speech = [(0.2, 1.0)], [(1.4, 2.2)]
    t = np.arange(48000 * 3) / 48000
    voice = np.sin(2 * np.pi * 180 * t) * np.sin(2 * np.pi * 4 * t) ** 2

    def track(own, other):  # own speech at 0.3, the partner's leaking in at 0.03 (-20 dB)
        x = 1e-3 * np.random.default_rng(0).standard_normal(t.size)
        for level, segs in ((0.3, own), (0.03, other)):
            for s, e in segs:
                on = (t >= s) & (t < e)
                x[on] += level * voice[on]
        return x

    import soundfile as sf

    layout_c_session(tmp_path, "Paris_05", 5)
    for role, x in (("expert", track(a_speech, b_speech)), ("novice", track(b_speech, a_speech))):
        sf.write(tmp_path / "Paris_05" / f"audio_{role}.wav", x, 48000, subtype="PCM_24")
    (session,) = discover("noxi", tmp_path)
    guarded = session_va(session, source="vad", vad=VadSettings(mode=1))
    naive = session_va(session, source="vad", vad=VadSettings(mode=1, crosstalk_margin_db=None))

    def speech_in(track, span):
        return sum(max(0.0, min(e, span[1]) - max(s, span[0])) for s, e in track)

    assert speech_in(naive.segments[0], (1.5, 2.1)) > 0.3  # the leak fools the plain VAD
    assert speech_in(guarded.segments[0], (1.5, 2.1)) < 0.1
    assert speech_in(guarded.segments[1], (1.5, 2.1)) > 0.5  # B's own speech is kept
    assert "cross-talk guard" in guarded.notes[0]


def test_crosstalk_guard_keeps_real_overlap():
    flags = np.array([1, 1, 1, 0], dtype=bool)
    a = FrameActivity(flags, np.array([-10, -10, -40, -60], np.float32), 0.03)
    b = FrameActivity(flags, np.array([-12, -30, -10, -60], np.float32), 0.03)
    (fa, fb), dropped = crosstalk_guard(a, b, 10.0)
    assert fa.tolist() == [True, True, False, False]  # frame 2: A is the leak
    assert fb.tolist() == [True, False, True, False]  # frame 1: B is the leak
    assert dropped == (1, 1)


def test_hygiene_merges_drops_and_clips_with_a_note_per_repair():
    segments = [(0.5, 1.0), (1.02, 1.5), (2.0, 2.03), (-0.2, 0.1), (2.9, 3.5), (1.6, 1.6)]
    out, notes = clean_segments(
        segments, SegmentHygiene(min_gap_s=0.05, min_speech_s=0.05), 3.0, "f"
    )
    assert out == [(0.0, 0.1), (0.5, 1.5), (2.9, 3.0)]
    assert notes == [
        "f: 1 zero-length (or clipped-away) segments dropped",
        "f: 2 segments clipped to the session [0, 3.000] s",
    ]  # the 0.02 s gap filled and the 0.03 s click dropped are hygiene, not repairs
    assert clean_segments(segments, RAW, None)[0][0] == (0.0, 0.1)
    assert clean_segments([(0.0, 1.0), (0.5, 2.0)], origin="g") == (
        [(0.0, 2.0)],
        ["g: 1 overlapping segments merged"],
    )
    assert clean_segments([(0.0, 1.0), (1.0, 2.0)], RAW) == ([(0.0, 1.0), (1.0, 2.0)], [])


@pytest.mark.parametrize(
    "segment, message",
    [
        ((1.0, 0.5), "ends .* before it starts"),
        ((0.0, float("nan")), "not a finite number"),
        ((0.0, float("inf")), "not a finite number"),
        ((500.0, 510.0), "outside the session"),  # starts 490 s after a 10 s session
        ((-40.0, -20.0), "outside the session"),
    ],
)
def test_hygiene_rejects_impossible_segments(segment, message):
    with pytest.raises(AnnotationFormatError, match=f"^vad_a.txt: .*{message}"):
        clean_segments([(0.1, 0.2), segment], duration_s=10.0, origin="vad_a.txt")


def test_hygiene_slack_grows_with_the_session():
    hygiene = SegmentHygiene()
    assert hygiene.slack_s(60.0) == 10.0 and hygiene.slack_s(1200.0) == 120.0
    out, notes = clean_segments([(1250.0, 1260.0), (5.0, 6.0)], hygiene, 1200.0, "x")
    assert out == [(5.0, 6.0)] and notes == ["x: 1 zero-length (or clipped-away) segments dropped"]


def test_flags_to_segments():
    assert flags_to_segments(np.array([0, 1, 1, 0, 1]), 0.5) == [(0.5, 1.5), (2.0, 2.5)]
    assert flags_to_segments(np.zeros(3), 0.5) == []


def test_no_source_is_a_clear_error(tmp_path):
    layout_b_session(tmp_path, "noxi", "val", 9, None, with_audio=False)
    for path in tmp_path.rglob("*transcript*"):
        path.unlink()
    (session,) = discover("noxi", tmp_path)
    with pytest.raises(VASourceError, match="available: none"):
        session_va(session)
    with pytest.raises(ValueError, match="unknown VA source"):
        session_va(session, source="magic")


def test_silero_without_extra_says_how_to_install(tmp_path):
    pytest.importorskip("torch")
    try:
        import silero_vad  # noqa: F401

        pytest.skip("silero-vad is installed")
    except ImportError:
        pass
    write_wav(tmp_path / "a.wav", 16000, "PCM_16")

    with pytest.raises(VASourceError, match=r"mmvap\[silero\]"):
        detect_speech(tmp_path / "a.wav", VadSettings(backend="silero"))


def test_nova_prefers_an_annotator_both_speakers_have(tmp_path):


    folder = layout_a_session(tmp_path, "001_2016-03-17_Paris", 1)
    shifted = [(s + 0.05, e + 0.05) for s, e in segments_for(1)[0]]
    write_annotation(
        folder / "voiceactivity.expert.ann.annotation", voiceactivity(shifted, "expert", "ann")
    )
    (session,) = discover("noxi", tmp_path)
    va = session_va(session)  # "ann" exists for the expert only: "gold" is common
    assert va.source == "nova:voiceactivity:gold"
    approx_tracks(va.segments, segments_for(1))
    with pytest.raises(VASourceError):
        session_va(session, source="nova", annotator="ann")  # the novice has no "ann" annotation
