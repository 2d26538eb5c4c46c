"""Configs: the shipped YAML files, dotted overrides, and errors that name the key."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rfusion_jax.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_hash,
    describe,
    load_config,
    to_dict,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def test_default_yaml_is_exactly_the_dataclass_defaults():
    assert load_config(CONFIGS / "default.yaml") == Config()


def test_default_yaml_lists_every_key():
    listed = yaml.safe_load((CONFIGS / "default.yaml").read_text())
    flat = {f"{s}.{k}" for s, sec in listed.items() for k in sec}
    assert flat == {key for key, _, _ in describe()}


def test_paper_yaml_holds_the_papers_constants():
    c = load_config(CONFIGS / "paper.yaml")
    assert c.rf.delta == 0.035 and c.fusion.k == 4
    assert (c.reward.zeta, c.reward.beta, c.reward.eta) == (5.0, 1.0, 0.1)
    assert c.train.gamma == 0.9 and c.train.batch_size == 128
    assert (c.train.buffer_size, c.train.min_buffer, c.train.iterations) == (1500, 1500, 11000)
    assert c.env.action_grid == (0.4, 0.6, 0.05)
    assert c.env.action_steps == (0.1, 0.15, 0.025)
    assert c.env.grid_shape == (5, 5, 3)  # 75 actions (fn. 6)
    assert (c.localize.stop_tol, c.localize.stop_consecutive) == (0.04, 2)
    assert c.rf.snr_threshold_db == 3.0 and c.grasp.attention_radius == 0.05
    lo, hi = c.workspace.lower, c.workspace.upper
    assert [round(b - a, 6) for a, b in zip(lo, hi)] == [0.7, 1.0, 0.3]
    assert c.rf.sigma == pytest.approx(0.0213, abs=1e-4)  # fn. 1: 90% within δ


def test_smoke_yaml_is_small():
    c = load_config(CONFIGS / "smoke.yaml")
    assert c.train.num_envs <= 8 and c.fusion.voxel_size >= 0.05 and c.camera.width <= 32


def test_overrides_apply_with_types():
    c = load_config(CONFIGS / "default.yaml", ["train.num_envs=4096", "rf.delta=0.02",
                                              "workspace.upper=[0.3, 0.4, 0.25]",
                                              "localize.loss=huber", "train.learning_rate=3e-4"])
    assert c.train.num_envs == 4096 and isinstance(c.train.num_envs, int)
    assert c.rf.delta == 0.02 and c.workspace.upper == (0.3, 0.4, 0.25)
    assert c.localize.loss == "huber" and c.train.learning_rate == 3e-4


def test_int_is_accepted_for_a_float_field():
    assert config_from_dict({"reward": {"zeta": 5}}).reward.zeta == 5.0


def test_configs_are_frozen_hashable_and_hashes_are_stable():
    a, b = Config(), load_config(CONFIGS / "default.yaml")
    assert hash(a) == hash(b) and config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash(config_from_dict({}, ["rf.delta=0.03"]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.rf.delta = 1.0  # type: ignore[misc]
    assert config_from_dict(to_dict(a)) == a  # round trip through plain dicts


@pytest.mark.parametrize("override, key, value", [
    ("rf.delta=-0.01", "rf.delta", -0.01),
    ("rf.delta=0", "rf.delta", 0),
    ("rf.delta=.nan", "rf.delta", None),
    ("rf.delta=abc", "rf.delta", "abc"),
    ("rf.nope=1", "rf.nope", 1),
    ("nosection.x=1", "nosection", None),
    ("train.num_envs=0", "train.num_envs", 0),
    ("train.num_envs=2.5", "train.num_envs", 2.5),
    ("train.num_envs=true", "train.num_envs", True),
    ("train.gamma=1.5", "train.gamma", 1.5),
    ("train.min_buffer=1000000", "train.min_buffer", 1000000),
    ("rf.outlier_rate=2", "rf.outlier_rate", 2),
    ("workspace.upper=[1, 2]", "workspace.upper", [1, 2]),
    ("workspace.upper=[-1, 0.5, 0.3]", "workspace.upper", None),
    ("localize.loss=l2", "localize.loss", "l2"),
    ("localize.min_inliers=2", "localize.min_inliers", 2),
    ("env.action_steps=[0.3, 0.15, 0.025]", "env.action_steps", None),
    ("camera.hfov_deg=200", "camera.hfov_deg", 200),
    ("rf=3", "rf", 3),
])
def test_bad_values_raise_config_error_naming_the_key(override, key, value):
    with pytest.raises(ConfigError) as err:
        load_config(CONFIGS / "default.yaml", [override])
    assert err.value.key == key
    assert f"'{key}'" in str(err.value)
    if value is not None:
        assert repr(err.value.value) in str(err.value) or str(value) in str(err.value)


def test_malformed_override_and_missing_file():
    with pytest.raises(ConfigError, match="section.key=value"):
        config_from_dict({}, ["train.num_envs"])
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(CONFIGS / "missing.yaml")


def test_bad_yaml_file_names_the_nested_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("rf:\n  delta: 0.03\nlocalize:\n  iterations: -3\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.key == "localize.iterations" and err.value.value == -3


def test_cli_reports_config_errors_in_one_line():
    out = subprocess.run([sys.executable, str(ROOT / "rfusion_cli.py"), "config", "--set",
                          "train.batch_size=-1"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "train.batch_size" in lines[0] and "-1" in lines[0]
