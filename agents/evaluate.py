"""Evaluation of a policy on a scene bank: paired episodes, ground-truth metrics (§7, §9)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.search import SearchEnv, SearchState, Task


def run_policy(env: SearchEnv, policy: Callable[[jax.Array], jax.Array], key: jax.Array,
               task: Task) -> SearchState:
    """One episode of `policy` (obs -> action) from reset until done."""
    k_reset, k_run = jax.random.split(key)
    state, obs = env.reset(k_reset, task)

    def body(carry, k):
        state, obs = carry
        state, obs, *_ = env.step(k, state, policy(obs))
        return (state, obs), None

    (state, _), _ = jax.lax.scan(body, (state, obs), jax.random.split(
        k_run, env.cfg.env.max_vantage_points - 1))
    return state


def evaluate(env: SearchEnv, episode: Callable[[jax.Array, Task], SearchState], tasks: Task,
             key: jax.Array) -> dict:
    """`episode(key, task) -> final state` over every task (leading axis), in one vmap.

    Episode i uses key fold_in(key, i) whatever the method, so methods compared with the same
    key share scenes, start poses and noise (paired trials). Returns numpy per-episode info.
    """
    n = jax.tree.leaves(tasks)[0].shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    info = jax.jit(jax.vmap(lambda k, t: env.info(episode(k, t))))(keys, tasks)
    return jax.tree.map(np.asarray, info)


def summary(info: dict, success_radius: float | None = None) -> dict:
    """Medians and 90th percentiles of error and travel, vantage points, success rate."""
    err = info["error"]
    return {"n": int(err.shape[0]), "median_error_m": float(np.median(err)),
            "p90_error_m": float(np.percentile(err, 90)),
            "median_travel_m": float(np.median(info["travelled"])),
            "p90_travel_m": float(np.percentile(info["travelled"], 90)),
            "median_vantage_points": float(np.median(info["vantage_points"])),
            "success_rate": float(np.mean(info["success"]))}
