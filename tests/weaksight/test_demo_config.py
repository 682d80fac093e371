"""The demo's scale knobs: the shipped configs load, the default file is the built-in default, bad values fail
with the field name."""

import pytest
from fixtures.paths import REPO_ROOT

from common.config import ConfigError
from weaksight.demo.config import DemoConfig, load_demo_config

DEMO = REPO_ROOT / "deploy" / "demo"


def test_default_file_is_the_builtin_default() -> None:
    assert load_demo_config(DEMO / "default.toml", {}) == DemoConfig()


@pytest.mark.parametrize("name", ["tiny.toml", "paper.toml"])
def test_shipped_configs_load(name: str) -> None:
    cfg = load_demo_config(DEMO / name, {})
    assert cfg.tau == 0.7 and cfg.eta == 1.0


def test_paper_config_is_paper_sized() -> None:
    cfg = load_demo_config(DEMO / "paper.toml", {})
    assert cfg.arch == "paper" and cfg.min_labels_per_category == 50 and cfg.label_fraction == 0.003


def test_bad_value_names_the_field() -> None:
    with pytest.raises(ConfigError, match="demo.tau"):
        load_demo_config(None, {"tau": 1.5})
    with pytest.raises(ConfigError, match="demo.not_a_knob"):
        load_demo_config(None, {"not_a_knob": 1})


def test_low_relief_switch_reaches_the_segmenter_config() -> None:
    from common.config import parse_overrides
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.node import SegmenterNodeConfig
    from weaksight.demo.flow import low_relief_sets

    for on, want in ((True, SegmenterConfig.low_relief()), (False, SegmenterConfig.without_relief())):
        cfg = SegmenterNodeConfig(**parse_overrides(low_relief_sets(on)[1::2]))
        assert cfg.segmenter == want
    assert SegmenterConfig.low_relief() != SegmenterConfig.without_relief()
    assert not load_demo_config(None, parse_overrides(["segmenter_low_relief=false"])).segmenter_low_relief
