from pathlib import Path

import pytest
import yaml

from gasmap import config
from gasmap.errors import ConfigError
from gasmap.geometry.config import GeometryConfig

REPO = Path(__file__).resolve().parents[2]


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match="unknown config key geometry.windw"):
        config.validate({"geometry": {"windw": 3}})
    with pytest.raises(ConfigError, match="unknown config key geometri"):
        config.validate({"geometri": {}})


def test_wrong_types_are_rejected():
    with pytest.raises(ConfigError, match="geometry.window: expected an integer"):
        config.validate({"geometry": {"window": "three"}})
    with pytest.raises(ConfigError, match="expected true/false"):
        config.validate({"geometry": {"icp": "yes"}})
    with pytest.raises(ConfigError, match="not one of"):
        config.validate({"geometry": {"predictor": "orb"}})
    with pytest.raises(ConfigError, match="stride must be >= 1"):
        config.validate({"subsample": {"stride": 0}})


def test_nested_and_optional_values():
    conf = config.validate({"geometry": {"vggt": {"weights": "/w/model.safetensors"}, "window": 4}})
    assert isinstance(conf["geometry"], GeometryConfig)
    assert conf["geometry"].window == 4
    assert conf["geometry"].vggt.weights == "/w/model.safetensors"
    assert conf["subsample"].max_frames is None
    # ints are accepted where floats are expected
    assert config.validate({"semantics": {"merge_iou": 1}})["semantics"].merge_iou == 1.0


def test_dotted_overrides_parse_yaml_values():
    raw = {}
    config.set_dotted(raw, "geometry.window=5")
    config.set_dotted(raw, "geometry.vggt.use_known_intrinsics=false")
    config.set_dotted(raw, "subsample.max_frames=null")
    assert raw == {"geometry": {"window": 5, "vggt": {"use_known_intrinsics": False}},
                   "subsample": {"max_frames": None}}
    with pytest.raises(ConfigError):
        config.set_dotted(raw, "geometry.window")


def test_section_json_round_trip():
    conf = config.parse_section("geometry", '{"window": 3, "icp": false}')
    assert conf.icp is False
    assert config.parse_section("geometry", config.to_dict(conf)) == conf
    with pytest.raises(ConfigError, match="not valid JSON"):
        config.parse_section("geometry", "{window: }")


def test_committed_schema_matches_code():
    committed = yaml.safe_load((REPO / "workflow/schemas/config.schema.yaml").read_text())
    assert committed == config.json_schema(), "run `make schema` to regenerate the config schema"


def test_committed_config_yaml_validates_and_covers_every_section():
    raw = yaml.safe_load((REPO / "config/config.yaml").read_text())
    parsed = config.validate(raw)
    assert set(config.SECTIONS) <= set(raw)
    for name, cls in config.SECTIONS.items():
        # every key of the code's defaults is documented in config.yaml
        assert set(config.to_dict(cls())) == set(raw[name]), f"config/config.yaml section {name} is stale"
        assert isinstance(parsed[name], cls)


def test_render_yaml_parses_back_to_defaults():
    raw = yaml.safe_load(config.render_yaml())
    assert {k: config.to_dict(v) for k, v in config.validate(raw).items()} == \
        {k: config.to_dict(v) for k, v in config.defaults().items()}
