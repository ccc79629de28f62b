import re

import pytest

from envs import LayoutConfig, RasterConfig, TrafficConfig, WorldConfig


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (LayoutConfig, {"lanes_per_direction": 0}, "lanes_per_direction"),
        (LayoutConfig, {"lanes_per_direction": (2, 0, 1, 1)}, "lanes_per_direction"),
        (LayoutConfig, {"num_arms": 1}, "num_arms"),
        (LayoutConfig, {"num_arms": 5}, "num_arms"),
        (LayoutConfig, {"arm_angles_deg": (0, 30, 180, 270)}, "arm_angles_deg"),
        (LayoutConfig, {"arm_angles_deg": (0, 90, 180)}, "arm_angles_deg"),  # 4 arms, 3 angles
        (LayoutConfig, {"lane_width_m": -3.5}, "lane_width_m"),
        (LayoutConfig, {"major_arms": (0, 0), "signalized": False}, "major_arms"),
        (LayoutConfig, {"major_arms": (0, 2)}, "major_arms"),  # signalized: no major road
        (LayoutConfig, {"signalized": False, "green_s": 20.0}, "green_s"),
        (RasterConfig, {"meters_per_pixel": 0.0}, "meters_per_pixel"),
        (RasterConfig, {"meters_per_pixel": -0.5}, "meters_per_pixel"),
        (RasterConfig, {"meters_per_pixel": 0.3}, "ahead_m + behind_m"),  # 50 m is not whole pixels
        (RasterConfig, {"image_size": (100, 120)}, "image_size"),
        (RasterConfig, {"ahead_m": 40.0, "behind_m": 10.0, "image_size": (500, 500)}, "image_size"),
        (TrafficConfig, {"max_vehicles": 0}, "max_vehicles"),
        (TrafficConfig, {"class_mix": (0, 0, 0)}, "class_mix"),
        (TrafficConfig, {"jaywalk_probability": 1.5}, "jaywalk_probability"),
        (WorldConfig, {"dt": 0.0}, "dt"),
        (WorldConfig, {"history_hz": 3.0}, "history_hz"),
        (WorldConfig, {"decision_hz": 3.0}, "decision_hz"),
        (WorldConfig, {"random_layout": True, "layout": {"num_arms": 3}}, "layout"),
        (WorldConfig, {"decision_hz": 10.0}, "decision_hz"),  # faster than control_hz
    ],
)
def test_bad_values_name_the_field(cls, kwargs, field):
    with pytest.raises(ValueError, match=re.escape(f"{cls.__name__}.{field}:")):
        cls(**kwargs)


def test_unknown_keys_are_errors_with_suggestions():
    with pytest.raises(ValueError, match="did you mean 'lane_width_m'"):
        LayoutConfig.from_dict({"lane_widht_m": 3.5})
    with pytest.raises(ValueError, match="unknown config key"):
        WorldConfig.from_dict({"traffic": {"max_vehicle": 3}})


def test_nested_dicts_and_defaults():
    cfg = WorldConfig.from_dict({"layout": {"num_arms": 3}, "raster": {"meters_per_pixel": 0.1}})
    assert cfg.layout.num_arms == 3 and cfg.layout.arm_angles_deg == (0.0, 90.0, 180.0)
    assert (cfg.raster.height, cfg.raster.width) == (500, 500)
    assert (RasterConfig().height, RasterConfig().width) == (100, 100)
    assert cfg.history_len == 5 and cfg.steps_per_sample == 5
    assert LayoutConfig(lanes_per_direction=2, num_arms=3).lanes == (2, 2, 2)
    assert RasterConfig(image_size=(100, 100)).image_size == (100, 100)


def test_configs_are_frozen_and_hashable():
    cfg = LayoutConfig()
    with pytest.raises(AttributeError):
        cfg.num_arms = 3  # type: ignore[misc]
    assert hash(cfg) == hash(LayoutConfig())


def _loaded_after(code: str) -> set[str]:
    """Top-level modules present in sys.modules after ``code`` runs in a fresh interpreter."""
    import json
    import subprocess
    import sys

    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return set(json.loads(r.stdout.splitlines()[-1]))


def test_predictor_imports_no_simulator():
    """Building a CNN's config or a model loads neither the RL APIs nor the physics and compiled world."""
    heavy = {"gymnasium", "pettingzoo", "pymunk", "numba", "envs"}
    loaded = _loaded_after("import predictor.registry; predictor.registry.build_model('mtp')")
    assert "torch" in loaded and "predictor" in loaded  # the probe saw the import
    assert not heavy & loaded, sorted(heavy & loaded)
    # the config base imports only the standard library (envs.config imports it: keep it that way)
    import sys

    new = _loaded_after("import predictor.config_base") - _loaded_after("pass")
    assert "predictor" in new
    assert new <= set(sys.stdlib_module_names) | {"predictor"}, sorted(new - set(sys.stdlib_module_names))


def test_config_base_is_shared_and_reexported():
    import envs.config
    from predictor.backbone import BackboneConfig
    from predictor.config_base import ConfigBase, fail
    from training.train import TrainConfig

    assert envs.config.ConfigBase is ConfigBase and envs.config.fail is fail and envs.config._fail is fail
    for cls in (LayoutConfig, WorldConfig, BackboneConfig, TrainConfig):
        assert issubclass(cls, ConfigBase)
    with pytest.raises(ValueError, match=r"^BackboneConfig.kind: 'vgg' is not one of"):
        BackboneConfig(kind="vgg")
    with pytest.raises(ValueError, match=r"^X.y: bad$"):
        fail("X", "y", "bad")
