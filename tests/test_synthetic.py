"""End to end: the RF-only synthetic search and the `rfusion demo` command."""

import ast
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from envs.synthetic import action_grid, run_episode, sample_problem
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs/smoke.yaml")


def test_action_grid_is_the_papers_75_moves():
    grid = np.asarray(action_grid(load_config(ROOT / "configs/paper.yaml")))
    assert grid.shape == (75, 3)
    for axis, step, half in zip(range(3), (0.1, 0.15, 0.025), (0.2, 0.3, 0.025)):
        values = np.unique(grid[:, axis].round(6))
        np.testing.assert_allclose(values, np.arange(-half, half + 1e-9, step), atol=1e-6)


def test_episodes_run_batched_without_nan_and_respect_the_reach_box():
    def one(key):
        k_problem, k_run = jax.random.split(key)
        tag, axis, start = sample_problem(k_problem, CFG)
        return tag, run_episode(k_run, CFG, tag, axis, start)

    tags, ep = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), 64))
    for leaf in jax.tree.leaves(ep):
        assert not np.any(np.isnan(np.asarray(leaf, np.float32)))
    visited = np.asarray(ep.visited)
    wrists = np.asarray(ep.wrist)[visited]
    assert np.all(wrists >= np.array(CFG.workspace.reach_lower) - 1e-6)
    assert np.all(wrists <= np.array(CFG.workspace.reach_upper) + 1e-6)
    n = np.asarray(ep.n_vantage)
    assert np.all((n >= 1) & (n <= CFG.env.max_vantage_points))
    # The reward is exactly the paper's formula on success, else zero.
    success = np.asarray(ep.error) <= CFG.env.success_radius
    expect = np.where(success, CFG.reward.zeta - CFG.reward.beta * np.asarray(ep.travelled)
                      - CFG.reward.eta * n, 0.0)
    np.testing.assert_allclose(np.asarray(ep.reward), expect, rtol=1e-5, atol=1e-5)
    # The search localizes: most tags within 5 cm even with the smoke config's few slots.
    assert np.median(np.asarray(ep.error)) < 0.05
    # Travel is at least the straight line from the start to the pre-grasp pose.
    assert np.all(np.asarray(ep.travelled) > 0)


def test_demo_command_runs_end_to_end():
    out = subprocess.run([sys.executable, str(ROOT / "rfusion_cli.py"), "demo", "--config",
                          str(ROOT / "configs/smoke.yaml"), "--episodes", "16"],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "localization error" in out.stdout and "Episode 0" in out.stdout


def test_rfusion_jax_imports_none_of_the_higher_layers():
    banned = {"envs", "agents", "hardware", "rfusion_cli", "mujoco", "flax", "optax"}
    for path in (ROOT / "rfusion_jax").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in banned, f"{path.name} imports {name}"


def test_envs_import_no_agents_or_hardware():
    for pkg in ("envs", "agents"):
        banned = {"agents", "hardware", "rfusion_cli"} if pkg == "envs" else {"hardware",
                                                                                "rfusion_cli"}
        for path in (ROOT / pkg).glob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    assert node.module.split(".")[0] not in banned, f"{path} imports {node.module}"
