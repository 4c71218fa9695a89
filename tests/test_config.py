"""Config loading: packaged configs, overrides, schema errors, YAML round trip."""

from __future__ import annotations

import pytest
import yaml

from vapmodel.config import Config, ConfigError, load_config, packaged_configs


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
    ],
)
def test_bad_overrides_say_which_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config("tiny", [override])


def test_unknown_config_name_lists_the_packaged_ones() -> None:
    with pytest.raises(ConfigError, match="tiny"):
        load_config("nonexistent")


def test_resolved_config_round_trips_through_yaml(tmp_path) -> None:
    config = load_config("tiny", ["model.layers=2"])
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config.to_dict()))
    assert load_config(path) == config
