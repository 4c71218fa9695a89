"""Config loading: packaged configs, overrides, schema errors, YAML round trip."""

from __future__ import annotations

import pytest
import yaml

from vapdata.build import BuildConfig
from vapdata.cli import COMMANDS
from vapdata.cli import main as vapdata_main
from vapdata.cliutil import build_parser
from vapdata.commands.build import config_from_args
from vapdata.settings import iter_settings, setting_range
from vapmodel.backbone_names import BACKBONE_OPTIONS, BACKBONES, COMMON_OPTIONS
from vapmodel.cli import main as vapmodel_main
from vapmodel.config import (
    BACKBONE_CONFIGS,
    Config,
    ConfigError,
    load_config,
    packaged_configs,
    require_pretrained_weights,
)


def test_every_packaged_config_loads() -> None:
    assert {"tiny", "talknet", "whisper_flamingo_small", "cpc_resnet"} <= set(packaged_configs())
    for name in packaged_configs():
        assert isinstance(load_config(name), Config)


def test_default_is_the_papers_talknet() -> None:
    config = load_config()
    assert config.backbone.name == "talknet"
    assert (config.model.finetune, config.model.lora_r, config.model.lora_alpha) == ("lora", 16, 16)
    assert config.model.causal is True


def test_overrides_are_parsed_as_yaml_values() -> None:
    config = load_config(
        "tiny", ["train.lr=3e-4", "model.causal=false", "data.languages=[en,fr]", "data.corpora=noxi,noxij"]
    )
    assert config.train.lr == pytest.approx(3e-4)
    assert config.model.causal is False
    assert config.data.languages == ["en", "fr"]
    assert config.data.corpora == ["noxi", "noxij"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.lrr=1", "unknown key"),
        ("model.modality=sound", "model.modality"),
        ("train.epochs=many", "train.epochs must be int"),
        ("no_equals_sign", "section.key=value"),
        ("data.future_s=1.0", "future_s"),
        ("backbone.options.freeze_batchnorm=false", "backbone.options.freeze_batchnorm.*no option"),
        ("backbone.options.batchnorm=running", "backbone.options.batchnorm.*frozen, batch"),
    ],
)
def test_bad_overrides_say_which_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config("tiny", [override])


def test_the_backbone_option_table_matches_the_factories() -> None:
    import inspect

    from vapmodel.backbones import _FACTORIES
    from vapmodel.backbones.whisper_flamingo import build_whisper_flamingo

    for name, factory in _FACTORIES.items():
        if name == "whisper_flamingo":
            factory = build_whisper_flamingo  # its factory passes **options through
        parameters = list(inspect.signature(factory).parameters)
        assert tuple(parameters) == (*COMMON_OPTIONS, *BACKBONE_OPTIONS[name]), name


def test_unknown_config_name_lists_the_packaged_ones() -> None:
    with pytest.raises(ConfigError, match="tiny"):
        load_config("nonexistent")


def test_resolved_config_round_trips_through_yaml(tmp_path) -> None:
    config = load_config("tiny", ["model.layers=2"])
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config.to_dict()))
    assert load_config(path) == config


def test_every_backbone_name_has_a_packaged_config() -> None:
    assert set(BACKBONE_CONFIGS) == set(BACKBONES)
    assert set(BACKBONE_CONFIGS.values()) <= set(packaged_configs())


@pytest.mark.parametrize(("backbone", "lora", "batch"), [("talknet", (16, 16), 8), ("whisper_flamingo", (32, 64), 4),
                                                         ("cpc_resnet", (None, None), 8)])
def test_backbone_flag_means_that_backbones_packaged_config(backbone: str, lora: tuple, batch: int) -> None:
    config = load_config(None, backbone=backbone)
    assert config.to_dict() == load_config(BACKBONE_CONFIGS[backbone]).to_dict()
    assert (config.model.lora_r, config.model.lora_alpha, config.data.batch_size) == (*lora, batch)
    assert config.backbone.name == backbone


def test_a_config_for_another_backbone_takes_the_backbones_own_settings() -> None:
    config = load_config("talknet", backbone="whisper_flamingo")
    assert config.backbone.name == "whisper_flamingo" and "checkpoint" not in config.backbone.options
    assert (config.model.lora_r, config.model.lora_alpha, config.data.batch_size) == (32, 64, 4)
    tiny = load_config("tiny", ["model.lora_r=8", "data.batch_size=2"], backbone="cpc_resnet")
    assert tiny.backbone.options["size"] == "tiny" and tiny.model.dim == 32  # the rest of --config stays
    assert (tiny.model.finetune, tiny.model.lora_r, tiny.data.batch_size) == ("frozen", 8, 2)  # --set wins
    assert load_config("tiny", backbone="talknet").to_dict() == load_config("tiny").to_dict()
    with pytest.raises(ConfigError, match="unknown backbone"):
        load_config(None, backbone="wav2vec")


@pytest.mark.parametrize(("name", "lora"), [("paper_talknet", (16, 16)), ("paper_whisper_flamingo", (32, 64)),
                                            ("paper_cpc_resnet", (None, None))])
def test_paper_profiles_hold_the_papers_settings(name: str, lora: tuple) -> None:
    config = load_config(name)
    assert config.model.causal is False and config.train.epochs == 8
    assert config.train.lr == pytest.approx(0.009) and config.train.warmup_frac == 0.0
    assert (config.model.lora_r, config.model.lora_alpha) == lora
    assert (config.data.context_s, config.data.stride_s, config.loss.mu) == (10.0, 0.5, pytest.approx(0.1))
    assert config.model.finetune == ("frozen" if name == "paper_cpc_resnet" else "lora")


def test_default_configs_stay_causal() -> None:
    for name in packaged_configs():
        assert load_config(name).model.causal is not name.startswith("paper_"), name


def test_adapting_a_backbone_without_pretrained_weights_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"no pretrained weights: set --set backbone.options.checkpoint=PATH"):
        require_pretrained_weights(load_config("talknet"))
    with pytest.raises(ConfigError, match="whisper_checkpoint"):
        require_pretrained_weights(load_config("whisper_flamingo_small"))
    require_pretrained_weights(load_config("talknet", ["model.finetune=full"]))  # from scratch, on purpose
    require_pretrained_weights(load_config("tiny"))
    weights = tmp_path / "pretrain_TalkSet.model"
    require_pretrained_weights(load_config("talknet", [f"backbone.options.checkpoint={weights}"]))


# --- one settings system for both programs (vapdata.settings) ----------------------------

# Settings whose values are open by nature: names resolved elsewhere, free text, paths.
OPEN_SETTINGS = {
    "backbone.options",  # checked by the backbone's factory
    "data.corpora", "data.languages", "data.feature_cache",  # selections and a folder
    "detector", "detector_options",  # a registry plugins extend (BuildConfig.check_detector); the detector
    "va_scheme", "va_annotator",  # names inside the corpus' annotations
}


@pytest.mark.parametrize("settings", [Config(), BuildConfig()], ids=["train", "build"])
def test_every_setting_has_a_range(settings) -> None:
    """Every value is either a switch or declared with its range or choices (setting())."""
    unchecked = [key for key, f, value in iter_settings(settings)
                 if not isinstance(value, bool) and key not in OPEN_SETTINGS and setting_range(f) is None]  # fmt: skip
    assert not unchecked, f"declare a range with setting(): {unchecked}"


def test_printed_train_config_reads_back_to_the_same_fingerprint(tmp_path, capsys) -> None:
    argv = ["train", "--config", "tiny", "--set", "train.lr=3e-3", "--fold", "1", "--print-config"]
    assert vapmodel_main(argv) == 0
    printed = tmp_path / "printed.yaml"
    printed.write_text(capsys.readouterr().out)
    expected = load_config("tiny", ["train.lr=3e-3", "data.fold=1"])
    assert load_config(printed).fingerprint() == expected.fingerprint()
    assert load_config(printed) == expected
    assert vapmodel_main(["train", "--config", str(printed), "--print-config"]) == 0
    assert capsys.readouterr().out == printed.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["printed.yaml"]  # nothing created


def test_printed_build_config_reads_back_to_the_same_fingerprint(tmp_path, capsys) -> None:
    root, out = tmp_path / "corpus", tmp_path / "shards"
    root.mkdir()
    flags = ["--crop", "box", "--shard-mb", "64", "--detector-option", "scale=1.1", "--av-shift"]
    argv = ["build", "noxi", "--root", str(root), "--out", str(out), "--set", "face_crf=18", *flags]
    assert vapdata_main([*argv, "--print-config"]) == 0
    printed = tmp_path / "printed.yaml"
    printed.write_text(capsys.readouterr().out)
    parser = build_parser("vapdata", "", COMMANDS, ["build"])
    expected = config_from_args(parser.parse_args(argv))
    assert (expected.crop, expected.face_crf, expected.shard_bytes, expected.av_shift) == ("box", 18, 64 << 20, True)
    assert expected.detector_options == {"scale": "1.1"}
    again = config_from_args(parser.parse_args(["build", "noxi", "--root", str(root), "--config", str(printed)]))
    assert again.fingerprint() == expected.fingerprint() and again == expected
    assert not out.exists()


def test_build_config_prints_without_a_corpus_but_a_build_needs_one(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert vapdata_main(["build", "--print-config", "--set", "face_crf=18"]) == 0
    assert "face_crf: 18" in capsys.readouterr().out
    for argv in (["build"], ["build", "noxi"], ["build", "--root", str(tmp_path)]):
        assert vapdata_main(argv) == 2
        assert "vapdata build noxi --root DIR" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_build_flags_win_over_set_which_wins_over_the_file(tmp_path) -> None:
    config = tmp_path / "build.yaml"
    config.write_text("face_crf: 10\nface_preset: fast\nchunk_s: 30\n")
    parser = build_parser("vapdata", "", COMMANDS, ["build"])
    args = parser.parse_args(["build", "noxi", "--root", str(tmp_path), "--config", str(config),
                              "--set", "face_crf=12", "--set", "chunk_s=20", "--face-crf", "14"])  # fmt: skip
    built = config_from_args(args)
    assert (built.face_crf, built.chunk_s, built.face_preset) == (14, 20.0, "fast")
