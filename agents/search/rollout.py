"""Episodes of a search policy: rollouts, paired keys and the per-episode metrics (§7, §9).

    state = run_policy(env, policy, key, task)           # one episode, policy(key, obs)
    info = evaluate(env, greedy_episode(env, q), tasks, key)   # every task, paired keys

Episode i of a batch uses `episode_keys(key, n)[i]` whatever the method, so methods run with
the same key on the same tasks share scenes, start poses and noise (paired trials).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agents.search.dqn import greedy_policy
from envs.search import SearchEnv, SearchState, Task


def rollout(env: SearchEnv, policy: Callable[[jax.Array, jax.Array], jax.Array],
            key: jax.Array, task: Task, stopping_rule: bool = True) -> tuple[SearchState, dict]:
    """One episode of `policy` (key, obs -> action) from reset until done or out of slots.

    Returns the final state and, per vantage point (leading axis: the reset, then each step),
    `env.info` plus the newest estimate and whether it was fresh (the stopping rule's
    history). With `stopping_rule=False` (static) it takes every slot, so the same run answers
    "what if it had stopped after n readings" (Fig. 8) or at another rule (Fig. 9).

    Args:
      env: the search environment.
      policy: (key, obs) -> () int action index into the action grid (§4.2).
      key: PRNG key of the episode (reset, then one per step).
      task: the `Task` (scene and tag) to search.
      stopping_rule: static; stop at the §8.2 rule (True) or take every slot.

    Returns:
      (state, steps): the final `SearchState` and a dict of arrays with leading axis
      T = 1 + max_vantage_points - start_points (config env.*): "estimate" (T, 3) m, "fresh"
      (T,) bool and `env.info`'s fields.
    """
    k_reset, k_run = jax.random.split(key)
    return rollout_from(env, policy, k_run, *env.reset(k_reset, task), stopping_rule)


def rollout_from(env: SearchEnv, policy: Callable[[jax.Array, jax.Array], jax.Array],
                 key: jax.Array, state: SearchState, obs: jax.Array,
                 stopping_rule: bool = True) -> tuple[SearchState, dict]:
    """`rollout` from a given first (state, obs) (`env.reset`'s, or `env.resume`'s, which
    starts from earlier rounds' carved cloud and readings): the policy steps until done or out
    of slots; `key` is split once per remaining step. Returns as `rollout`."""
    def record(state):
        return {**env.info(state), "estimate": state.history[-1], "fresh": state.history_ok[-1]}

    def body(carry, k):
        state, obs = carry
        k_act, k_step = jax.random.split(k)
        state, obs, *_ = env.step(k_step, state, policy(k_act, obs), stopping_rule)
        return (state, obs), record(state)

    first = record(state)
    (state, _), steps = jax.lax.scan(body, (state, obs), jax.random.split(
        key, env.cfg.env.max_vantage_points - env.cfg.env.start_points))
    return state, jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, steps)


def run_policy(env: SearchEnv, policy: Callable[[jax.Array, jax.Array], jax.Array],
               key: jax.Array, task: Task) -> SearchState:
    """The final state of one episode of `policy` (key, obs -> action)."""
    return rollout(env, policy, key, task)[0]


def episode_keys(key: jax.Array, n: int) -> jax.Array:
    """Episode i's key, fold_in(key, i), whatever the method: methods run with the same keys
    on the same tasks share scenes, start poses and noise (paired trials)."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))


def bank_episode_keys(seed: int, bank_index: int, n: int) -> jax.Array:
    """The keys of a bank's `n` episodes when several banks are evaluated together: episode i
    of bank b has fold_in(fold_in(key(seed), b), i), for the search and the retrieval alike."""
    return episode_keys(jax.random.fold_in(jax.random.PRNGKey(seed), bank_index), n)


def paired(fn: Callable[[jax.Array, Task], dict], tasks: Task, keys: jax.Array) -> dict:
    """`fn(key, task)` over every (key, task) pair (leading axis) in one jitted vmap, as
    numpy."""
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(fn))(keys, tasks))


def evaluate(env: SearchEnv, episode: Callable[[jax.Array, Task], SearchState], tasks: Task,
             key: jax.Array) -> dict:
    """`episode(key, task) -> final state` over every task with `episode_keys(key, n)`;
    returns numpy per-episode `env.info`."""
    keys = episode_keys(key, jax.tree.leaves(tasks)[0].shape[0])
    return paired(lambda k, t: env.info(episode(k, t)), tasks, keys)


def greedy_infos(env: SearchEnv, network, params, keys: jax.Array, tasks: Task) -> dict:
    """Per-episode `env.info` of the greedy policy of `network` with `params` over every
    (key, task) pair (leading axis); traceable, so that `params` can be an argument of one
    compiled program rather than constants of a new one."""
    episode = greedy_episode(env, greedy_policy(network, params))
    return jax.vmap(lambda k, t: env.info(episode(k, t)))(keys, tasks)


def greedy_episode(env: SearchEnv, policy: Callable[[jax.Array], jax.Array]):
    """episode(key, task) running a deterministic policy obs -> action."""
    return lambda k, t: run_policy(env, lambda _, obs: policy(obs), k, t)


def summary(info: dict) -> dict:
    """Medians and 90th percentiles of error (norm and per axis) and travel, vantage points,
    success rate; metres, success as a fraction."""
    err, xyz = info["error"], info["error_xyz"]
    return {"n": int(err.shape[0]), "median_error_m": float(np.median(err)),
            "p90_error_m": float(np.percentile(err, 90)),
            "median_error_xyz_m": np.median(xyz, axis=0).tolist(),
            "p90_error_xyz_m": np.percentile(xyz, 90, axis=0).tolist(),
            "median_travel_m": float(np.median(info["travelled"])),
            "p90_travel_m": float(np.percentile(info["travelled"], 90)),
            "median_vantage_points": float(np.median(info["vantage_points"])),
            "success_rate": float(np.mean(info["success"]))}


def concatenate(parts: list):
    """Pytrees (tasks, per-episode info) joined along their leading (episode) axis."""
    return jax.tree.map(lambda *x: np.concatenate(x), *parts)


def sample_episodes(tasks: Task, n: int | None, seed: int) -> Task:
    """`n` of the episodes, drawn without replacement with `seed` and kept in bank order;
    every episode when `n` is None or not fewer than there are."""
    if n is not None and n < 1:
        raise ValueError(f"episodes={n}: must be at least 1")
    total = jax.tree.leaves(tasks)[0].shape[0]
    if n is None or n >= total:
        return tasks
    idx = np.sort(np.random.default_rng(seed).choice(total, n, replace=False))
    return jax.tree.map(lambda x: x[idx], tasks)
