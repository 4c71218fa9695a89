"""Whisper encoder: log-mel, strict loading of official layouts, equivalence, causality."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import in_chunks
from transformers import WhisperConfig, WhisperFeatureExtractor, WhisperForConditionalGeneration
from transformers.models.whisper.modeling_whisper import WhisperEncoder as HFWhisperEncoder

from vapmodel.backbones.causal import set_causal
from vapmodel.backbones.checkpoints import CheckpointError
from vapmodel.backbones.streaming import set_context_frames
from vapmodel.backbones.whisper import (
    WHISPER_SIZES,
    WhisperDims,
    WhisperEncoder,
    WhisperLogMel,
    load_whisper_encoder,
)

WIDTH, HEADS, LAYERS, MELS = 64, 4, 2, 80
MEL_FRAMES = 100  # 1 s: 50 encoder frames

# openai-whisper encoder names -> transformers' (../shared/docs/reference.md §5), written out independently.
OPENAI_TO_HF = {
    "attn.query": "self_attn.q_proj",
    "attn.key": "self_attn.k_proj",
    "attn.value": "self_attn.v_proj",
    "attn.out": "self_attn.out_proj",
    "attn_ln": "self_attn_layer_norm",
    "mlp.0": "fc1",
    "mlp.2": "fc2",
    "mlp_ln": "final_layer_norm",
}


def openai_to_hf(state: dict[str, torch.Tensor], positions: int) -> dict[str, torch.Tensor]:
    converted = {}
    for key, value in state.items():
        if key == "positional_embedding":
            converted["embed_positions.weight"] = value[:positions]
            continue
        if key.startswith("ln_post."):
            key = "layer_norm." + key[len("ln_post."):]
        elif key.startswith("blocks."):
            _, index, rest = key.split(".", 2)
            for theirs, ours in OPENAI_TO_HF.items():
                if rest.startswith(theirs + "."):
                    rest = ours + rest[len(theirs):]
                    break
            key = f"layers.{index}.{rest}"
        converted[key] = value
    return converted


def openai_sinusoids(length: int, channels: int) -> torch.Tensor:
    """openai-whisper's position table, written out literally."""
    increment = np.log(10000) / (channels // 2 - 1)
    inv = torch.exp(-increment * torch.arange(channels // 2))
    scaled = torch.arange(length)[:, np.newaxis] * inv[np.newaxis, :]
    return torch.cat([torch.sin(scaled), torch.cos(scaled)], dim=1)


def openai_encoder_forward(state: dict[str, torch.Tensor], mel: torch.Tensor, heads: int) -> torch.Tensor:
    """A literal re-implementation of openai-whisper's AudioEncoder.forward on a state dict
    (scaled q and k by d^-0.25 each, softmax, pre-LN blocks), sliced positions."""
    x = F.gelu(F.conv1d(mel, state["conv1.weight"], state["conv1.bias"], padding=1))
    x = F.gelu(F.conv1d(x, state["conv2.weight"], state["conv2.bias"], stride=2, padding=1))
    x = x.permute(0, 2, 1)
    x = x + state["positional_embedding"][: x.shape[1]]
    width = x.shape[-1]
    layers = len({k.split(".")[1] for k in state if k.startswith("blocks.")})
    for i in range(layers):
        p = f"blocks.{i}."

        def ln(t, name, p=p):
            return F.layer_norm(t, (width,), state[p + name + ".weight"], state[p + name + ".bias"])

        h = ln(x, "attn_ln")
        q = F.linear(h, state[p + "attn.query.weight"], state[p + "attn.query.bias"])
        k = F.linear(h, state[p + "attn.key.weight"])
        v = F.linear(h, state[p + "attn.value.weight"], state[p + "attn.value.bias"])
        n_batch, n_ctx, n_state = q.shape
        scale = (n_state // heads) ** -0.25
        q = q.view(n_batch, n_ctx, heads, -1).permute(0, 2, 1, 3) * scale
        k = k.view(n_batch, n_ctx, heads, -1).permute(0, 2, 3, 1) * scale
        v = v.view(n_batch, n_ctx, heads, -1).permute(0, 2, 1, 3)
        w = F.softmax((q @ k).float(), dim=-1)
        wv = (w @ v).permute(0, 2, 1, 3).flatten(start_dim=2)
        x = x + F.linear(wv, state[p + "attn.out.weight"], state[p + "attn.out.bias"])
        h = ln(x, "mlp_ln")
        h = F.linear(F.gelu(F.linear(h, state[p + "mlp.0.weight"], state[p + "mlp.0.bias"])),
                     state[p + "mlp.2.weight"], state[p + "mlp.2.bias"])
        x = x + h
    return F.layer_norm(x, (width,), state["ln_post.weight"], state["ln_post.bias"])


def random_openai_encoder_state(seed: int = 0, width: int = WIDTH, layers: int = LAYERS) -> dict:
    """Encoder weights in openai naming, all random (layer norms too)."""
    generator = torch.Generator().manual_seed(seed)
    state = {}
    shapes = {"conv1.weight": (width, MELS, 3), "conv1.bias": (width,),
              "conv2.weight": (width, width, 3), "conv2.bias": (width,),
              "ln_post.weight": (width,), "ln_post.bias": (width,)}
    for i in range(layers):
        p = f"blocks.{i}."
        shapes.update({
            p + "attn.query.weight": (width, width), p + "attn.query.bias": (width,),
            p + "attn.key.weight": (width, width),
            p + "attn.value.weight": (width, width), p + "attn.value.bias": (width,),
            p + "attn.out.weight": (width, width), p + "attn.out.bias": (width,),
            p + "attn_ln.weight": (width,), p + "attn_ln.bias": (width,),
            p + "mlp.0.weight": (4 * width, width), p + "mlp.0.bias": (4 * width,),
            p + "mlp.2.weight": (width, 4 * width), p + "mlp.2.bias": (width,),
            p + "mlp_ln.weight": (width,), p + "mlp_ln.bias": (width,),
        })
    for key, shape in shapes.items():
        scale = 0.3 if len(shape) > 1 else 0.1
        value = torch.randn(shape, generator=generator) * scale
        state[key] = value + 1.0 if key.endswith("ln.weight") or key.endswith("ln_post.weight") else value
    state["positional_embedding"] = openai_sinusoids(1500, width)
    return state


def save_openai_checkpoint(path, encoder_state: dict, width=WIDTH, heads=HEADS, layers=LAYERS) -> None:
    dims = {"n_mels": MELS, "n_audio_ctx": 1500, "n_audio_state": width, "n_audio_head": heads,
            "n_audio_layer": layers, "n_vocab": 51865, "n_text_ctx": 448, "n_text_state": width,
            "n_text_head": heads, "n_text_layer": 1}
    model_state = {f"encoder.{k}": v for k, v in encoder_state.items()}
    model_state["decoder.token_embedding.weight"] = torch.zeros(8, width)
    torch.save({"dims": dims, "model_state_dict": model_state}, path)


def hf_encoder(state: dict, positions: int, heads: int = HEADS) -> HFWhisperEncoder:
    config = WhisperConfig(d_model=WIDTH, encoder_layers=LAYERS, encoder_attention_heads=heads,
                           encoder_ffn_dim=4 * WIDTH, num_mel_bins=MELS, max_source_positions=positions,
                           decoder_layers=1, decoder_attention_heads=heads, decoder_ffn_dim=4 * WIDTH)
    encoder = HFWhisperEncoder(config).eval()
    encoder.load_state_dict(openai_to_hf(state, positions), strict=True)
    return encoder


@pytest.fixture
def mel() -> torch.Tensor:
    return torch.randn(2, MELS, MEL_FRAMES, generator=torch.Generator().manual_seed(1))


def test_log_mel_matches_transformers_feature_extractor():
    rng = np.random.default_rng(0)
    quiet = (rng.standard_normal(8000) * 0.01).astype(np.float32)
    loud = (rng.standard_normal(8000) * 0.5).astype(np.float32)
    for n_mels in (80, 128):
        extractor = WhisperFeatureExtractor(feature_size=n_mels)
        ours = WhisperLogMel(n_mels)(torch.from_numpy(np.stack([quiet, loud])))
        assert ours.shape == (2, n_mels, 50)
        for row, wave in enumerate((quiet, loud)):  # the max - 8 floor is per sample
            theirs = extractor(wave, sampling_rate=16000, padding="longest", return_tensors="np")
            np.testing.assert_allclose(ours[row].numpy(), theirs.input_features[0], atol=1e-5)


def test_causal_log_mel_ignores_future_audio():
    audio = torch.randn(1, 6400) * 0.1
    later = audio.clone()
    later[:, 3200:] = torch.randn(1, 3200)  # louder future: would also move the max floor
    causal = WhisperLogMel(80, causal=True)
    first, second = causal(audio), causal(later)
    assert first.shape == (1, 80, 40)
    torch.testing.assert_close(first[..., :20], second[..., :20], rtol=0, atol=0)
    assert not torch.allclose(first[..., 20:], second[..., 20:])
    centred = WhisperLogMel(80, causal=False)
    assert not torch.allclose(centred(audio)[..., :20], centred(later)[..., :20])


def test_openai_checkpoint_matches_openai_forward_and_transformers(tmp_path, mel):
    state = random_openai_encoder_state()
    path = tmp_path / "tiny.pt"
    save_openai_checkpoint(path, state)
    encoder = load_whisper_encoder(path).eval()
    assert encoder.dims.heads == HEADS and encoder.dims.width == WIDTH
    with torch.no_grad():
        ours = encoder(mel)
        literal = openai_encoder_forward(state, mel, HEADS)
        theirs = hf_encoder(state, MEL_FRAMES // 2)(mel).last_hidden_state
    assert ours.shape == (2, MEL_FRAMES // 2, WIDTH)
    torch.testing.assert_close(ours, literal, atol=1e-4, rtol=0)
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=0)


def test_sinusoids_equal_openai_table():
    encoder = WhisperEncoder(WHISPER_SIZES["tiny"])
    torch.testing.assert_close(encoder.positional_embedding, openai_sinusoids(1500, 384))


def test_hugging_face_folder_loads_and_matches(tmp_path, mel):
    config = WhisperConfig(d_model=WIDTH, encoder_layers=LAYERS, encoder_attention_heads=HEADS,
                           encoder_ffn_dim=4 * WIDTH, num_mel_bins=MELS,
                           max_source_positions=MEL_FRAMES // 2, decoder_layers=1,
                           decoder_attention_heads=HEADS, decoder_ffn_dim=4 * WIDTH, vocab_size=100,
                           max_target_positions=16, pad_token_id=0, bos_token_id=1, eos_token_id=2,
                           decoder_start_token_id=1)
    torch.manual_seed(0)
    model = WhisperForConditionalGeneration(config).eval()
    with torch.no_grad():
        for name, param in model.model.encoder.named_parameters():
            if "layer_norm" in name:
                param.add_(torch.randn_like(param) * 0.1)
    model.save_pretrained(tmp_path)
    encoder = load_whisper_encoder(tmp_path).eval()
    with torch.no_grad():
        torch.testing.assert_close(encoder(mel), model.model.encoder(mel).last_hidden_state,
                                   atol=1e-4, rtol=0)


def lightning_checkpoint(encoder_state: dict, width: int) -> dict:
    state = {f"model.encoder.{k}": v for k, v in encoder_state.items()}
    state["model.encoder.video_projection.weight"] = torch.zeros(width, 1024)
    state["model.encoder.video_projection_scalar"] = torch.tensor(1.0)
    state["model.encoder.video_model.w2v_model.layer_norm.weight"] = torch.ones(2048)
    state["model.decoder.blocks.0.gated_x_attn.query.weight"] = torch.zeros(width, width)
    return {"state_dict": state, "epoch": 3, "hyper_parameters": {"model_name": "tiny"}}


def test_lightning_checkpoint_with_and_without_size(tmp_path):
    dims = WHISPER_SIZES["tiny"]
    state = random_openai_encoder_state(seed=2, width=dims.width, layers=dims.layers)
    path = tmp_path / "flamingo.ckpt"
    torch.save(lightning_checkpoint(state, dims.width), path)
    mel = torch.randn(1, MELS, 40)
    reference = openai_encoder_forward(state, mel, dims.heads)
    for size in (None, "tiny", "tiny.en"):
        encoder = load_whisper_encoder(path, size=size).eval()
        assert encoder.dims.heads == dims.heads
        with torch.no_grad():
            torch.testing.assert_close(encoder(mel), reference, atol=1e-4, rtol=0)
    with pytest.raises(CheckpointError, match="not Whisper base"):
        load_whisper_encoder(path, size="base")


def test_strict_loading_lists_bad_keys(tmp_path):
    state = random_openai_encoder_state()
    del state["blocks.1.mlp.2.bias"]
    state["blocks.0.attn.key.bias"] = torch.zeros(WIDTH)
    state["conv2.bias"] = torch.zeros(WIDTH + 1)
    path = tmp_path / "broken.pt"
    save_openai_checkpoint(path, state)
    with pytest.raises(CheckpointError) as error:
        load_whisper_encoder(path)
    message = str(error.value)
    assert "missing" in message and "blocks.1.mlp.2.bias" in message
    assert "unexpected" in message and "blocks.0.attn.key.bias" in message
    assert "mis-shaped" in message and "conv2.bias" in message


def test_not_a_whisper_checkpoint(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": {}}, path)
    with pytest.raises(CheckpointError, match="not an openai-whisper checkpoint"):
        load_whisper_encoder(path)


def test_causal_encoder_ignores_future_mel(mel):
    torch.manual_seed(0)
    encoder = WhisperEncoder(WhisperDims(width=WIDTH, heads=HEADS, layers=LAYERS),
                             causal=True).eval()
    changed = mel.clone()
    changed[..., 40:] += torch.randn_like(changed[..., 40:])  # mel frames >= 40
    with torch.no_grad():
        first, second = encoder(mel), encoder(changed)
        # output i sees mel frames <= 2i + 1: outputs 0..19 must not move
        torch.testing.assert_close(first[:, :20], second[:, :20], atol=1e-6, rtol=0)
        assert not torch.allclose(first[:, 20:], second[:, 20:])
        set_causal(encoder, False)
        assert not torch.allclose(encoder(mel)[:, :20], encoder(changed)[:, :20])


def test_rejects_windows_longer_than_the_position_table():
    encoder = WhisperEncoder(WhisperDims(n_ctx=10, width=WIDTH, heads=HEADS, layers=1))
    with pytest.raises(ValueError, match="more than Whisper's"):
        encoder(torch.zeros(1, MELS, 22))


def test_real_sizes_match_transformers_parameter_counts():
    """Built on the meta device only: no memory, no training."""
    for size in ("tiny", "small", "medium", "large-v2", "large-v3"):
        dims = WHISPER_SIZES[size]
        with torch.device("meta"):
            ours = WhisperEncoder(dims)
            config = WhisperConfig(d_model=dims.width, encoder_layers=dims.layers,
                                   encoder_attention_heads=dims.heads, encoder_ffn_dim=4 * dims.width,
                                   num_mel_bins=dims.n_mels, max_source_positions=dims.n_ctx)
            theirs = HFWhisperEncoder(config)
        n_ours = sum(p.numel() for p in ours.parameters()) + ours.positional_embedding.numel()
        assert n_ours == sum(p.numel() for p in theirs.parameters()), size


# ---------------------------------------------------------------- bounded context, streaming


def test_causal_log_mel_floor_follows_the_recent_maximum_and_streams():
    audio = torch.randn(1, 640 * 20) * 0.01
    audio[:, :640] *= 1e4  # a loud first frame raises the max - 8 floor for a while only
    log_mel = WhisperLogMel(80, causal=True)
    later = audio[:, 640 * 6 :]  # the same frames without the loud start
    assert not torch.allclose(log_mel(audio)[..., 4 * 12 :], log_mel(later)[..., 4 * 6 :])  # unbounded: for ever
    set_context_frames(log_mel, 5)
    bounded = log_mel(audio)
    torch.testing.assert_close(bounded[..., 4 * 12 :], log_mel(later)[..., 4 * 6 :], rtol=0, atol=1e-6)
    torch.testing.assert_close(in_chunks(log_mel, audio, [640, 1280, 640 * 17]), bounded, rtol=0, atol=1e-6)


def test_causal_encoder_uses_one_position_so_it_runs_past_30_s_and_streams(mel):
    torch.manual_seed(0)
    encoder = WhisperEncoder(WhisperDims(n_ctx=10, width=WIDTH, heads=HEADS, layers=LAYERS), causal=True).eval()
    set_context_frames(encoder, 3)  # attention to the last 6 encoder frames
    with torch.no_grad():
        whole = encoder(mel)  # 50 encoder frames > n_ctx = 10
        later = encoder(mel[..., 40:])  # the same audio, 20 encoder frames later in the window
    assert whole.shape == (2, 50, WIDTH)
    # shift-invariant with a bounded receptive field: far enough in, the window start does not matter
    torch.testing.assert_close(later[:, 20:], whole[:, 40:], atol=1e-5, rtol=0)
    per_video_frame = [4] * (MEL_FRAMES // 4)  # one video frame (4 mel frames) per step
    torch.testing.assert_close(in_chunks(encoder, mel, per_video_frame, out_dim=1), whole, atol=1e-5, rtol=0)
