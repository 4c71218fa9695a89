"""StreamingPredictor: frame-by-frame outputs equal one whole-session pass, bounded memory, refusals."""

from __future__ import annotations

import inspect
import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from helpers import FrameConvBackbone, batchnorms, randomise_batchnorm_statistics

from vapdata.build.config import BuildConfig, BuildConfigFile
from vapdata.constants import BUILD_CONFIG_NAME, NO_FACE_GREY, SAMPLES_PER_FRAME
from vapdata.faces import FaceDetector, LiveFaceTracker, register_detector
from vapmodel.config import ModelConfig, load_config
from vapmodel.frontend import empty_frontend_state, frontend_frames, frontend_step
from vapmodel.model import MMVAP, build_model
from vapmodel.objective import p_now_p_future
from vapmodel.runs import RunInfo, save_weights, write_run_files
from vapmodel.stream import StreamingError, StreamingPredictor

SESSION_FRAMES = 1500  # one minute at 25 fps
STEPPED_FRAMES = 60  # frames fed one at a time through step(); the rest through steps()


def tiny_model(name: str, *overrides: str) -> MMVAP:
    """A tiny causal MM-VAP with a 2 s context limit (so an hour-long stream is 30 limits)."""
    torch.manual_seed(0)
    config = load_config("tiny", [f"backbone.name={name}", "model.context_limit_s=2.0", *overrides])
    return build_model(config).eval()


def session(frames: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Audio (2, 640·T), faces (2, T, 112, 112) and a face-present mask (2, T) with gaps."""
    gen = torch.Generator().manual_seed(seed)
    audio = (torch.rand(2, frames * SAMPLES_PER_FRAME, generator=gen) * 2 - 1) * 0.5
    faces = torch.randint(0, 256, (2, frames, 112, 112), generator=gen, dtype=torch.uint8)
    mask = torch.ones(2, frames, dtype=torch.bool)
    mask[0, frames // 3 : frames // 3 + 40] = False
    mask[1, frames // 2 :: 7] = False
    return audio, faces, mask


def whole_session(model: MMVAP, audio, faces, mask) -> dict[str, np.ndarray]:
    """model.predict over the whole session in one pass (absent faces mid-grey)."""
    faces = torch.where(mask[..., None, None], faces, torch.full_like(faces, NO_FACE_GREY))
    with torch.no_grad():
        out = model.predict(audio[None], faces[None])
    p_now, p_future = p_now_p_future(out.vap_logits[0].softmax(-1))
    return {"p_now": p_now.numpy(), "p_future": p_future.numpy(), "va": out.va_logits[0].sigmoid().numpy()}


def streamed(predictor: StreamingPredictor, audio, faces, mask, chunks=(1, 7, 25, 50)) -> dict[str, np.ndarray]:
    """The first STEPPED_FRAMES frames through step(), the rest through steps() in varied chunks."""
    rows: dict[str, list[np.ndarray]] = {"p_now": [], "p_future": [], "va": []}
    for t in range(STEPPED_FRAMES):
        out = predictor.step(audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t], mask[:, t])
        assert out.frame == t and out.p_now.shape == (2,)
        for key in rows:
            rows[key].append(getattr(out, key)[None])
    t, index = STEPPED_FRAMES, 0
    while t < audio.shape[1] // SAMPLES_PER_FRAME:
        n = chunks[index % len(chunks)]
        out = predictor.steps(audio[:, t * SAMPLES_PER_FRAME : (t + n) * SAMPLES_PER_FRAME], faces[:, t : t + n],
                              mask[:, t : t + n])
        assert out.frame == t
        for key in rows:
            rows[key].append(getattr(out, key))
        t, index = t + out.p_now.shape[0], index + 1
    return {key: np.concatenate(value) for key, value in rows.items()}


@pytest.mark.parametrize("name", ["talknet", "whisper_flamingo", "cpc_resnet"])
def test_stream_equals_whole_session_predict(name: str) -> None:
    model = tiny_model(name)
    audio, faces, mask = session(SESSION_FRAMES)
    expected = whole_session(model, audio, faces, mask)
    got = streamed(StreamingPredictor(model), audio, faces, mask)
    for key in expected:
        assert got[key].shape == expected[key].shape == (SESSION_FRAMES, 2)
        np.testing.assert_allclose(got[key], expected[key], atol=1e-4, rtol=0, err_msg=key)


def test_stream_memory_is_bounded_by_the_context_limit_not_the_stream_length() -> None:
    audio, faces, _ = session(150)
    sizes = {}
    for limit in ("0.4", "1.2"):  # 10 and 30 frames
        predictor = StreamingPredictor(tiny_model("talknet", f"model.context_limit_s={limit}"))
        sizes[limit] = []
        for t in range(150):
            predictor.step(audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t])
            sizes[limit].append(predictor.state_bytes())
    assert sizes["0.4"][10] == sizes["0.4"][60] == sizes["0.4"][149]  # 15 context limits: flat
    assert sizes["1.2"][30] == sizes["1.2"][149]
    assert sizes["0.4"][149] < sizes["1.2"][149]  # what is kept scales with the limit


def test_reset_starts_the_stream_again() -> None:
    predictor = StreamingPredictor(tiny_model("talknet"))
    audio, faces, _ = session(8)
    first = [predictor.step(audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t]) for t in range(8)]
    predictor.reset()
    again = predictor.step(audio[:, :SAMPLES_PER_FRAME], faces[:, 0])
    assert again.frame == 0 and predictor.frame == 1
    np.testing.assert_array_equal(again.p_now, first[0].p_now)


def test_absent_faces_are_fed_mid_grey_and_reported() -> None:
    predictor = StreamingPredictor(tiny_model("talknet"))
    grey = StreamingPredictor(predictor.model)
    audio, faces, _ = session(3)
    for t in range(3):
        frame_audio = audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME]
        masked = predictor.step(frame_audio, faces[:, t], mask=np.array([True, False]))
        blanked = faces[:, t].clone()
        blanked[1] = NO_FACE_GREY
        reference = grey.step(frame_audio, blanked)
        np.testing.assert_array_equal(masked.mask, [True, False])
        np.testing.assert_allclose(masked.p_now, reference.p_now, atol=1e-6)
    assert not predictor.step(audio[:, :SAMPLES_PER_FRAME]).mask.any()  # faces=None: no face


def test_properties_and_bad_frames() -> None:
    predictor = StreamingPredictor(tiny_model("talknet"))
    assert predictor.frame_hz == 25 and predictor.context_frames == 50
    with pytest.raises(StreamingError, match=r"audio must be \(2, 640\)"):
        predictor.step(np.zeros((2, 320), np.float32))
    with pytest.raises(StreamingError, match=r"faces must be \(2, 112, 112\) uint8"):
        predictor.step(np.zeros((2, 640), np.float32), np.zeros((2, 112, 112), np.float32))


def test_non_causal_and_non_incremental_models_are_refused() -> None:
    with pytest.raises(StreamingError, match="not causal"):
        StreamingPredictor(tiny_model("talknet", "model.causal=false"))
    model = MMVAP(FrameConvBackbone(), ModelConfig(dim=16, layers=1, heads=2))
    with pytest.raises(StreamingError, match="no incremental form"):
        StreamingPredictor(model)


def test_lora_model_streams_merged_and_leaves_the_model_unchanged() -> None:
    model = tiny_model("talknet", "model.finetune=lora")
    for name, parameter in model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(parameter, std=0.5)  # make the adapters matter
    audio, faces, mask = session(30)
    expected = whole_session(model, audio, faces, mask)
    predictor = StreamingPredictor(model)
    assert predictor.model is not model
    got = predictor.steps(audio, faces, mask)
    np.testing.assert_allclose(got.p_now, expected["p_now"], atol=1e-4, rtol=0)
    assert any("lora_" in name for name, _ in model.named_parameters())


def test_prepared_model_folds_batchnorms_with_the_same_outputs() -> None:
    model = tiny_model("talknet")
    norms = batchnorms(model)
    randomise_batchnorm_statistics(model, torch.Generator().manual_seed(3), 1.0)
    audio, faces, mask = session(30)
    expected = whole_session(model, audio, faces, mask)
    prepared = StreamingPredictor(model).model
    assert prepared is not model and StreamingPredictor(prepared).model is prepared
    left = batchnorms(prepared)
    assert 0 < len(left) < len(norms)  # those after a sum or an activation stay
    assert len(batchnorms(model)) == len(norms)
    got = whole_session(prepared, audio, faces, mask)
    for key in expected:
        np.testing.assert_allclose(got[key], expected[key], atol=1e-5, rtol=0)


class CentreFaceDetector(FaceDetector):
    """Test detector: one face box in the frame centre, half the frame high, on every frame."""

    name = "centre"

    def detect(self, frame: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        height, width = frame.shape
        side = height / 2
        return np.array([[width / 2 - side / 2, height / 4, width / 2 + side / 2, 3 * height / 4, 1.0]], np.float32)

    def _detect(self, small, sizes):
        raise AssertionError("not reached: detect() is overridden")


def centre_build_config() -> BuildConfig:
    """Build settings with the centre test detector (registered first: settings name known detectors)."""
    register_detector("centre", CentreFaceDetector)
    return BuildConfig(detector="centre", crop="talknet")


def camera_frames(n: int) -> list[np.ndarray]:
    gen = np.random.default_rng(4)
    return [gen.integers(0, 256, (180, 320, 3), dtype=np.uint8) for _ in range(n)]


def test_step_frames_tracks_faces_like_the_build_and_takes_no_camera():
    build_config = centre_build_config()
    predictor = StreamingPredictor(tiny_model("talknet"), build_config)
    reference = predictor.new_stream()
    trackers = [LiveFaceTracker.from_build_config(build_config) for _ in range(2)]
    audio, _, _ = session(4)
    for t, frame in enumerate(camera_frames(4)):
        frame_audio = audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME]
        out = predictor.step_frames(frame_audio, (frame, None if t == 2 else frame))
        crop_a, present_a, box_a = trackers[0].update(frame)
        crops, mask = np.stack([crop_a, crop_a]), np.array([present_a, t != 2])
        if t != 2:
            trackers[1].update(frame)
        expected = reference.step(frame_audio, crops, mask)
        np.testing.assert_array_equal(out.mask, mask)
        np.testing.assert_array_equal(out.boxes[0], box_a)
        assert np.isnan(out.boxes[1]).all() == (t == 2)
        np.testing.assert_allclose(out.p_now, expected.p_now, atol=1e-6)
    assert out.mask[0]  # the detector's face was found and used


def test_step_frames_needs_the_build_config(tmp_path):
    predictor = StreamingPredictor(tiny_model("talknet"))
    with pytest.raises(StreamingError, match="no build config"):
        predictor.step_frames(np.zeros((2, SAMPLES_PER_FRAME), np.float32), camera_frames(2))


def test_from_run_loads_weights_and_the_build_config_beside_the_run(tmp_path):
    build_config = centre_build_config()
    model = tiny_model("talknet")
    config = load_config("tiny", ["backbone.name=talknet", "model.context_limit_s=2.0"])
    write_run_files(tmp_path, config, RunInfo(shards=str(tmp_path / "absent"), causal=True))
    save_weights(model, tmp_path / "best.safetensors")
    (tmp_path / BUILD_CONFIG_NAME).write_text(json.dumps(BuildConfigFile(build_config).to_dict()))
    predictor = StreamingPredictor.from_run(tmp_path)
    assert predictor.build_config == build_config
    audio, faces, _ = session(3)
    direct = StreamingPredictor(model)
    for t in range(3):
        frame_audio = audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME]
        np.testing.assert_allclose(predictor.step(frame_audio, faces[:, t]).p_now,
                                   direct.step(frame_audio, faces[:, t]).p_now, atol=1e-6)
    predictor.step_frames(audio[:, :SAMPLES_PER_FRAME], camera_frames(2))


def test_streams_over_one_model_in_threads_keep_their_own_state():
    base = StreamingPredictor(tiny_model("talknet"))
    sessions = [session(20, seed=seed) for seed in (5, 6, 7)]
    alone = [base.new_stream().steps(audio, faces, mask).p_now for audio, faces, mask in sessions]

    def run(index: int) -> np.ndarray:
        predictor, (audio, faces, mask) = base.new_stream(), sessions[index]
        rows = [predictor.step(audio[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t], mask[:, t])
                for t in range(20)]
        return np.stack([row.p_now for row in rows])

    with ThreadPoolExecutor(max_workers=3) as pool:
        together = list(pool.map(run, range(3)))
    for expected, got in zip(alone, together):
        np.testing.assert_allclose(got, expected, atol=1e-5)


# ---------------------------------------------------------------- explicit state


def frames_of(audio, faces, mask, start: int, stop: int):
    return audio[:, start * SAMPLES_PER_FRAME : stop * SAMPLES_PER_FRAME], faces[:, start:stop], mask[:, start:stop]


@pytest.mark.parametrize("name", ["talknet", "whisper_flamingo", "cpc_resnet"])
def test_frames_one_at_a_time_and_in_chunks_agree_and_the_state_stays_bounded(name: str) -> None:
    """Context 10 frames; CPC's recurrent window (32 frames) is the longest memory: after
    it the state's size and shapes stay as they are, over 6 context limits more."""
    n_frames, filled = 100, 34
    audio, faces, mask = session(n_frames, seed=8)
    single = StreamingPredictor(tiny_model(name, "model.context_limit_s=0.4"))
    chunked = single.new_stream()
    rows, sizes, shapes = [], [], []
    for t in range(n_frames):
        frame_audio, frame_faces, frame_mask = frames_of(audio, faces, mask, t, t + 1)
        rows.append(single.step(frame_audio, frame_faces[:, 0], frame_mask[:, 0]).p_now)
        sizes.append(single.state_bytes())
        shapes.append({key: tuple(value.shape) for key, value in single.state.items()})
    chunks, t = [], 0
    for size in (1, 3, 7, 2, 16, 5, 40, 26):
        chunks.append(chunked.steps(*frames_of(audio, faces, mask, t, t + size)).p_now)
        t += size
    assert t == n_frames
    np.testing.assert_allclose(np.concatenate(chunks), np.stack(rows), atol=1e-5, rtol=0)
    assert len(set(sizes[filled:])) == 1 and sizes[filled] == chunked.state_bytes()
    assert all(shape == shapes[filled] for shape in shapes[filled:])
    assert sizes[0] < sizes[filled]  # the windowed histories grew to their bound first


def test_the_step_function_is_pure_and_its_state_plain_tensors() -> None:
    """``model.step(inputs, state)`` twice from the same state: the same outputs and state,
    and the state passed in unchanged; no ambient registry holds anything of a stream."""
    model = StreamingPredictor(tiny_model("talknet")).model
    audio, faces, _ = session(12, seed=9)
    with torch.inference_mode():
        _, state = model.step(audio[None, :, : 8 * SAMPLES_PER_FRAME], faces[None, :, :8], {})
        before = {key: value.clone() for key, value in state.items()}
        nxt = audio[None, :, 8 * SAMPLES_PER_FRAME :], faces[None, :, 8:]
        first, first_state = model.step(*nxt, state)
        second, second_state = model.step(*nxt, state)
    assert all(isinstance(value, torch.Tensor) for value in state.values())
    assert state.keys() == before.keys() and all(torch.equal(state[k], before[k]) for k in before)
    torch.testing.assert_close(first.vap_logits, second.vap_logits, rtol=0, atol=0)
    assert first_state.keys() == second_state.keys()
    assert all(torch.equal(first_state[k], second_state[k]) for k in first_state)
    # the 3D stem's input tail: the frontend's only entry, with a fixed shape (speakers, 1, 4, 112, 112)
    (tail,) = (key for key in state if key.startswith("backbone.model.visualFrontend"))
    assert state[tail].shape == (2, 1, 4, 112, 112)
    import vapmodel.backbones.streaming as streaming

    assert "ContextVar" not in inspect.getsource(streaming)


def test_a_nan_frame_is_repaired_with_one_warning_and_the_next_frames_are_finite() -> None:
    predictor = StreamingPredictor(tiny_model("talknet", "model.context_limit_s=4.0"))
    reference = predictor.new_stream()
    audio, faces, _ = session(20, seed=10)
    bad = audio.clone()
    bad[0, 5 * SAMPLES_PER_FRAME + 7] = float("nan")
    bad[1, 5 * SAMPLES_PER_FRAME + 9 : 5 * SAMPLES_PER_FRAME + 12] = float("inf")
    silenced = bad.nan_to_num(0.0, 0.0, 0.0)
    with pytest.warns(RuntimeWarning, match=r"frame 5: 4 non-finite audio sample\(s\) .* replaced by 0") as caught:
        for t in range(20):
            got = predictor.step(bad[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t])
            expected = reference.step(silenced[:, t * SAMPLES_PER_FRAME : (t + 1) * SAMPLES_PER_FRAME], faces[:, t])
            assert np.isfinite(got.p_now).all() and np.isfinite(got.va).all()
            np.testing.assert_allclose(got.p_now, expected.p_now, atol=1e-6)
        predictor.steps(bad[:, : 10 * SAMPLES_PER_FRAME], faces[:, :10])  # repaired again, not warned again
    assert len([w for w in caught if issubclass(w.category, RuntimeWarning)]) == 1
    assert predictor.repaired_samples == 8
    predictor.reset()
    assert predictor.repaired_samples == 0 and predictor.state == {}


@pytest.mark.parametrize("name", ["talknet", "whisper_flamingo"])
def test_the_frontend_seam_carries_its_fixed_shape_state_from_block_to_block(name: str) -> None:
    backbone = StreamingPredictor(tiny_model(name)).model.backbone
    faces = torch.randint(0, 256, (2, 12, 112, 112), generator=torch.Generator().manual_seed(11)).float()
    inputs = backbone.frontend_features(faces)
    zeros = empty_frontend_state(backbone, 2)
    (tail,) = zeros.values()
    assert tail.shape[:3] == (2, 1, backbone.frontend_lead_frames) and not tail.any()
    with torch.no_grad():
        (whole,) = backbone.frontend(**inputs).values()
        first, state = frontend_step(backbone, {k: v[:, :5] for k, v in inputs.items()}, zeros)
        second, _ = frontend_step(backbone, {k: v[:, 5:] for k, v in inputs.items()}, state)
        blocks = frontend_frames(backbone, inputs, block_frames=4)
        fresh, _ = frontend_step(backbone, {k: v[:, :5] for k, v in inputs.items()}, {})
    assert state.keys() == zeros.keys() and state[next(iter(state))].shape == tail.shape
    joined = torch.cat([*first.values(), *second.values()], 1)
    torch.testing.assert_close(joined, whole, atol=1e-5, rtol=0)
    torch.testing.assert_close(next(iter(blocks.values())), whole, atol=1e-5, rtol=0)
    torch.testing.assert_close(next(iter(fresh.values())), next(iter(first.values())), atol=0, rtol=0)
