"""The issue-5 bar's check of a policy (`agents.search.bar.bar_evaluator`): one compiled program
for every set of parameters, with the figures of a per-policy evaluation."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import agents.search.bar as bar
from agents.search.dqn import QNetwork, greedy_policy
from agents.search.rollout import evaluate, greedy_episode
from envs.search import OBS_SIZE, SearchEnv
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def test_one_compile_checks_every_policy_and_agrees_with_evaluating_each(monkeypatch):
    cfg = load_config(ROOT / "configs/smoke.yaml",
                      ["env.max_vantage_points=10", "train.hidden=[32, 32]"])
    env, network = SearchEnv(cfg), QNetwork(75, (32, 32))
    tasks, key = bar.bar_tasks(per_bank=2), jax.random.PRNGKey(bar.BAR_KEY_SEED)
    traces = []
    infos = bar.greedy_infos
    monkeypatch.setattr(bar, "greedy_infos", lambda *a: traces.append(1) or infos(*a))
    array = (0.02, 3.0)
    point = bar.bar_evaluator(env, network, tasks, key, array)
    params = [network.init(jax.random.PRNGKey(s), jnp.zeros((1, OBS_SIZE))) for s in (0, 1)]
    points = [point(p) for p in params]
    assert len(traces) == 1  # the second policy reuses the first one's program
    info = evaluate(env, greedy_episode(env, greedy_policy(network, params[1])), tasks, key)
    error, travel = float(np.median(info["error"])), float(np.median(info["travelled"]))
    assert points[1]["median_error_m"] == pytest.approx(error, abs=1e-6)
    assert points[1]["median_travel_m"] == pytest.approx(travel, abs=1e-6)
    assert points[1]["travel_ratio"] == pytest.approx(array[1] / travel, rel=1e-6)
    assert points[1]["bar_met"] == (array[1] / travel >= bar.TRAVEL_RATIO_BAR
                                    and error - array[0] <= bar.ERROR_GAP_BAR)
