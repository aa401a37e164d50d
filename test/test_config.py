"""Typed YAML configuration: shipped files load, typos and wrong types are named."""

import pytest

from hero_slam_core.config import (
    SlamConfig,
    config_path,
    load_config,
    shipped_config_dir,
)
from hero_slam_core.errors import ConfigError

SHIPPED = ["tum", "replica", "scannet", "synthetic", "cpu"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_load(name):
    cfg = load_config([config_path(name)])
    assert isinstance(cfg, SlamConfig)


def test_tum_has_co_slam_values():
    cfg = load_config([config_path("tum")])
    assert cfg.loss.sdf == 5000.0 and cfg.loss.free_space == 10.0 and cfg.render.truncation == 0.05
    assert cfg.render.n_uniform == 64 and cfg.render.n_near_surface == 21
    assert cfg.tracking.iterations == 10 and cfg.tracking.n_pixels == 1024
    assert cfg.mapping.first_frame_iterations == 1000 and cfg.mapping.n_rays == 2048


def test_cpu_profile_reduces_budget_and_later_files_win(tmp_path):
    full = load_config([config_path("tum")])
    cpu = load_config([config_path("tum"), config_path("cpu")])
    assert cpu.tracking.n_pixels < full.tracking.n_pixels
    assert cpu.mapping.n_rays < full.mapping.n_rays
    assert cpu.loss.sdf == full.loss.sdf  # the profile changes budgets, not the method
    user = tmp_path / "mine.yaml"
    user.write_text("tracking:\n  iterations: 42\n")
    assert load_config([config_path("tum"), config_path("cpu"), user]).tracking.iterations == 42


def test_unknown_key_is_named_with_file(tmp_path):
    bad = tmp_path / "typo.yaml"
    bad.write_text("tracking:\n  iteratons: 5\n")
    with pytest.raises(ConfigError, match=r"typo.yaml.*tracking\.iteratons"):
        load_config([bad])


@pytest.mark.parametrize(
    "text, key",
    [
        ("tracking:\n  iterations: 2.5\n", "tracking.iterations"),
        ("tracking:\n  iterations: true\n", "tracking.iterations"),
        ("render:\n  far: fast\n", "render.far"),
        ("mapping:\n  background: 1\n", "mapping.background"),
        ("scene:\n  bounds: 3\n", "scene.bounds"),
        ("tracking: 3\n", "tracking"),
        ("warping:\n  max_keypoint_patches: lots\n", "warping.max_keypoint_patches"),  # int or null
    ],
)
def test_wrong_types_are_named(tmp_path, text, key):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config([bad])


def test_null_is_accepted_where_a_setting_may_be_none(tmp_path):
    f = tmp_path / "ok.yaml"
    f.write_text("warping:\n  max_keypoint_patches: null\n")
    assert load_config([config_path("profiles/feature_metric"), f]).warping.max_keypoint_patches is None
    assert load_config([config_path("profiles/feature_metric")]).warping.max_keypoint_patches == 16


def test_int_is_accepted_for_float(tmp_path):
    f = tmp_path / "ok.yaml"
    f.write_text("render:\n  far: 6\n")
    assert load_config([f]).render.far == 6.0


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config([tmp_path / "nope.yaml"])
    broken = tmp_path / "broken.yaml"
    broken.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config([broken])
    with pytest.raises(ConfigError, match="no shipped configuration"):
        config_path("nonexistent")
    assert (shipped_config_dir() / "tum.yaml").is_file()
