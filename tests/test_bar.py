"""The issue-5 bar's check of a policy (`agents.search.bar.bar_evaluator`): one compiled program
for every set of parameters, with the figures of a per-policy evaluation."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import agents.search.bar as bar
from agents.search.dqn import QNetwork, greedy_policy
from agents.search.rollout import episode_keys, greedy_episode, paired
from envs.scenes import BURIED_CATEGORIES, CATEGORIES, load_bank
from envs.search import OBS_SIZE, SearchEnv
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def test_one_compile_checks_every_policy_on_every_draw_and_agrees_with_evaluating_each(
        monkeypatch):
    cfg = load_config(ROOT / "configs/smoke.yaml",
                      ["env.max_vantage_points=10", "train.hidden=[32, 32]"])
    env, network = SearchEnv(cfg), QNetwork(75, (32, 32))
    tasks, seeds = bar.bar_tasks(per_bank=2), (bar.BAR_KEY_SEED, 7)
    traces = []
    infos = bar.greedy_infos
    monkeypatch.setattr(bar, "greedy_infos", lambda *a: traces.append(1) or infos(*a))
    arrays = [(0.02, 3.0), (0.03, 2.5)]
    point = bar.bar_evaluator(env, network, tasks, arrays, seeds)
    params = [network.init(jax.random.PRNGKey(s), jnp.zeros((1, OBS_SIZE))) for s in (0, 1)]
    points = [point(p) for p in params]
    assert len(traces) == 1  # the second policy reuses the first one's program, both draws
    # the draws: the same episodes, draw d with the keys that `evaluate` gives seed d
    all_tasks, keys = bar.draws(tasks, seeds)
    n = len(tasks.tag)
    for d, seed in enumerate(seeds):
        np.testing.assert_array_equal(keys[d * n:(d + 1) * n],
                                      episode_keys(jax.random.PRNGKey(seed), n))
        for a, b in zip(jax.tree.leaves(all_tasks), jax.tree.leaves(tasks), strict=True):
            np.testing.assert_array_equal(a[d * n:(d + 1) * n], b)
    # every draw's figures are those of evaluating the policy on that draw's episodes (one
    # batch of all draws, as the check runs them: float32 rounding depends on the batch)
    episode = greedy_episode(env, greedy_policy(network, params[1]))
    info = paired(lambda k, t: env.info(episode(k, t)), all_tasks, keys)
    for d, (draw, array) in enumerate(zip(points[1]["draws"], arrays, strict=True)):
        error = float(np.median(info["error"][d * n:(d + 1) * n]))
        travel = float(np.median(info["travelled"][d * n:(d + 1) * n]))
        assert draw["median_error_m"] == pytest.approx(error, abs=1e-6)
        assert draw["median_travel_m"] == pytest.approx(travel, abs=1e-6)
        assert draw["travel_ratio"] == pytest.approx(array[1] / travel, rel=1e-6)
        assert draw["error_gap_m"] == pytest.approx(error - array[0], abs=1e-6)
        assert draw["bar_met"] == (array[1] / travel >= bar.TRAVEL_RATIO_BAR
                                   and error - array[0] <= bar.ERROR_GAP_BAR)
    assert points[1]["draws"][0] == {k: points[1][k] for k in points[1]["draws"][0]}
    assert points[1]["holds"] == all(d["bar_met"] for d in points[1]["draws"])


def test_the_bars_episodes_are_the_five_fig7_banks_and_not_the_buried_ones():
    shipped = sorted(p.stem for p in (ROOT / "data").glob("eval_*.npz"))
    assert len(shipped) == len(CATEGORIES) + len(BURIED_CATEGORIES)  # the buried ones are there
    tasks = bar.bar_tasks(per_bank=1)
    first = [load_bank(ROOT / "data" / f"eval_{c}.npz").task(0) for c in sorted(CATEGORIES)]
    np.testing.assert_array_equal(tasks.tag, np.stack([t.tag for t in first]))
