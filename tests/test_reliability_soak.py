"""The soak (issue 20, item 3) on the CPU: 20,000 auto-resetting steps of `benchmarks/soak.py`
over the five evaluation categories and the training bank, random and greedy actions, at
configs/smoke.yaml sizes; nothing non-finite, no wrist out of reach, no negative travel."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from envs.scenes import EVAL_CATEGORIES
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("soak", ROOT / "benchmarks" / "soak.py")
soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soak)
CFG = load_config(ROOT / "configs" / "smoke.yaml")


def _batch(n=3, **change):
    """A batch of `n` fake before/after states, observations and infos, all sound."""
    mid = 0.5 * (np.asarray(CFG.workspace.reach_lower) + np.asarray(CFG.workspace.reach_upper))
    state = SimpleNamespace(wrist=jnp.tile(mid, (n, 1)), travelled=jnp.full(n, 0.5),
                            estimate=jnp.zeros((n, 3)), done=jnp.zeros(n, bool))
    new = SimpleNamespace(wrist=jnp.tile(mid, (n, 1)), travelled=jnp.full(n, 0.7),
                          estimate=jnp.zeros((n, 3)), done=jnp.zeros(n, bool))
    parts = {"state": state, "new": new, "obs": jnp.zeros((n, 16)), "reward": jnp.zeros(n),
             "done": jnp.zeros(n, bool),
             "info": {"travelled": jnp.full(n, 0.9), "error": jnp.full(n, 0.01)}}
    for name, value in change.items():
        where, _, field = name.partition("__")
        if field:
            setattr(parts[where], field, value) if where in ("state", "new") else \
                parts[where].__setitem__(field, value)
        else:
            parts[where] = value
    return parts


@pytest.mark.parametrize("change, count", [
    ({}, None),
    ({"obs": jnp.zeros((3, 16)).at[1, 4].set(jnp.nan)}, "nonfinite_obs"),
    ({"reward": jnp.array([0.0, jnp.inf, 0.0])}, "nonfinite_reward"),
    ({"new__estimate": jnp.zeros((3, 3)).at[2, 0].set(jnp.nan)}, "nonfinite_estimate"),
    ({"info__error": jnp.array([0.0, 0.0, jnp.nan])}, "nonfinite_estimate"),
    ({"new__wrist": jnp.zeros((3, 3)).at[:, 2].set(CFG.workspace.reach_upper[2] + 0.01)},
     "wrist_out_of_reach"),
    ({"new__travelled": jnp.array([0.7, 0.4, 0.7])}, "negative_travel"),  # shrank
    ({"info__travelled": jnp.array([0.9, -0.1, 0.9])}, "negative_travel"),
])
def test_step_counts_count_each_violation_it_names(change, count):
    b = _batch(**change)
    got = {k: int(v) for k, v in soak.step_counts(CFG, b["state"], b["new"], b["obs"],
                                                  b["reward"], b["done"], b["info"]).items()}
    want = {k: 0 for k in soak.COUNTS}
    if count is not None:
        want[count] = 3 if count == "wrist_out_of_reach" else 1
    assert {k: got[k] for k in soak.COUNTS} == want


@pytest.mark.slow  # each of 104 environments takes 11 steps per segment: 1-3 episodes; 18
# segments (9 banks, 2 action sources) of 104 x 11 steps: 20,592 steps (160 ran 31,680)
def test_soak_of_20000_cpu_steps_over_every_bank_and_both_action_sources_finds_nothing(
        tmp_path):
    """`benchmarks/soak.py` as a user runs it: its own process, XLA's default flags (the
    suite's compile-fast ones run these 20,000 steps 1.4x slower, tests/conftest.py)."""
    out = tmp_path / "soak.json"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--steps", "20000",
                    "--config", str(ROOT / "configs" / "smoke.yaml"), "--num-envs", "104",
                    "--chunk", "11", "--out", str(out)], cwd=ROOT, env=env, check=True,
                   timeout=900)
    r = json.loads(out.read_text())
    assert r["complete"] and r["steps_run"] >= 20_000
    assert {(s["category"], s["actions"]) for s in r["segments"]} == {
        (c, a) for c in (*EVAL_CATEGORIES, "train") for a in soak.ACTIONS}
    assert sum(s["steps"] for s in r["segments"]) == r["steps_run"]
    assert r["totals"]["episodes"] > 0
    assert {k: r["totals"][k] for k in soak.COUNTS} == {k: 0 for k in soak.COUNTS}
    assert r["all_zero"]
