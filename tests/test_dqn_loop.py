"""The jitted DQN loop end to end on smoke-sized environments: progress, replay, learning and
the training stopping rule (a file of its own so that the suite's workers share the heavy
training tests evenly; the sweep in one compile is tests/test_sweep.py)."""

import dataclasses
from pathlib import Path

import jax
import numpy as np
import pytest

from agents.search.dqn import make_train, td_loss, training_config
from envs.scenes import load_bank
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs/smoke.yaml", ["train.log_interval=5"])


@pytest.fixture(scope="module")
def tasks():
    bank = load_bank(ROOT / "data/train.npz", expect_category="train")
    scenes, targets = bank.episodes()
    return bank.tasks(scenes[:16], targets[:16])


def test_train_runs_jitted_and_learns_something(tasks):
    reports = []
    train = make_train(CFG, tasks, report=lambda m: reports.append(float(m["iteration"])))
    carry0 = jax.jit(train.init)(jax.random.PRNGKey(0))
    carry, summary = jax.jit(train)(jax.random.PRNGKey(0))
    jax.effects_barrier()
    assert reports == [5.0, 10.0, 15.0, 20.0]  # progress through jax.debug.callback
    assert int(carry.iteration) == CFG.train.iterations
    # one transition per environment step, except from environments waiting for a fresh start
    steps = CFG.train.iterations * CFG.train.num_envs
    live = steps * (1.0 - float(summary["waiting_fraction"]))
    assert int(carry.replay.size) == round(live) and int(carry.replay.size) > steps // 2
    for leaf in jax.tree.leaves(carry.params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # learned: on every transition it saw, against the final target network, the trained
    # Q-network's TD loss is below the untrained one's (20% below on this seed)
    n = int(carry.replay.size)
    seen = tuple(x[:n] for x in (carry.replay.obs, carry.replay.action, carry.replay.reward,
                                 carry.replay.next_obs, carry.replay.done))
    loss = [float(td_loss(p, carry.target_params, train.network, seen, CFG.train.gamma,
                          CFG.train.double_dqn)) for p in (carry0.params, carry.params)]
    assert loss[1] < 0.9 * loss[0], loss
    assert np.isfinite(float(summary["loss"])) and float(summary["episodes"]) > 0


def test_training_episodes_stop_under_the_training_rule(tasks):
    cfg = load_config(ROOT / "configs/smoke.yaml",
                      ["train.stop_tol=0.02", "train.stop_consecutive=3"])
    trained = make_train(cfg, tasks).env.cfg
    assert (trained.localize.stop_tol, trained.localize.stop_consecutive) == (0.02, 3)
    assert dataclasses.replace(trained, localize=cfg.localize) == cfg  # nothing else differs
    assert training_config(cfg).localize != cfg.localize
    assert training_config(CFG) == CFG  # same rule in smoke.yaml: the same environment
