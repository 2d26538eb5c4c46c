"""The quality bar of issue 5 (point 4): a greedy policy against the 9-point array scan on every
`data/eval_*.npz` episode, paired keys.

The bar is met when the array's median travel is at least `TRAVEL_RATIO_BAR` times the policy's
and the policy's median error is within `ERROR_GAP_BAR` of the array's. `benchmarks/train.py`
and `rfusion sweep` check it with these functions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from agents.search.baselines import array_scan
from agents.search.rollout import concatenate, episode_keys, evaluate, greedy_infos
from envs.scenes import load_bank
from envs.search import SearchEnv, Task
from rfusion_jax.files import REPO_ROOT

TRAVEL_RATIO_BAR, ERROR_GAP_BAR = 1.9, 0.005  # issue 5, point 4
BAR_KEY_SEED = 1  # the episodes' keys: episode_keys(PRNGKey(1), n)


def bar_tasks(per_bank: int | None = None) -> Task:
    """Every episode of every `data/eval_*.npz` bank, in bank order; with `per_bank`, only the
    first `per_bank` episodes of each."""
    if per_bank is not None and per_bank < 1:
        raise ValueError(f"episodes per bank = {per_bank}: must be at least 1")
    banks = [load_bank(p) for p in sorted((REPO_ROOT / "data").glob("eval_*.npz"))]
    return concatenate([b.tasks(*(x[:per_bank] for x in b.episodes())) for b in banks])


def medians(info: dict) -> tuple[float, float]:
    """(median error, median travel) of per-episode `env.info`, metres."""
    return float(np.median(info["error"])), float(np.median(info["travelled"]))


def array_medians(env: SearchEnv, tasks: Task, key: jax.Array) -> tuple[float, float]:
    """The 9-point array scan's median error and travel on the bar's episodes."""
    return medians(evaluate(env, lambda k, t: array_scan(env, k, t), tasks, key))


def bar_verdict(error: float, travel: float, array: tuple[float, float]) -> dict:
    """A policy's median `error` and `travel` against the array scan's `array` (median error,
    median travel): the travel ratio, the error gap (m) and whether the bar is met."""
    ratio, gap = array[1] / travel, error - array[0]
    return {"travel_ratio": ratio, "error_gap_m": gap,
            "bar_met": bool(ratio >= TRAVEL_RATIO_BAR and gap <= ERROR_GAP_BAR)}


def greedy_medians(env: SearchEnv, network, tasks: Task, key: jax.Array,
                   params_like=None) -> Callable[[Any], tuple[float, float]]:
    """params -> (median error, median travel) (m) of the greedy policy of `network` with
    `params` on `tasks`: one compiled program for every call (the parameters, keys and episodes
    are its arguments, not constants), so checking a policy after each chunk of training costs
    no compile. Given `params_like` (the parameters or their shapes), it is compiled here, ahead
    of the first call (in a thread beside other compiles, say)."""
    keys = episode_keys(key, jax.tree.leaves(tasks)[0].shape[0])
    infos = jax.jit(lambda params, keys, tasks: greedy_infos(env, network, params, keys, tasks))
    if params_like is not None:
        infos = infos.lower(params_like, keys, tasks).compile()
    return lambda params: medians(jax.tree.map(np.asarray, infos(params, keys, tasks)))


def bar_point(error: float, travel: float, array: tuple[float, float]) -> dict:
    """A policy's median `error` and `travel` (m) with its `bar_verdict` against `array`."""
    return {"median_error_m": error, "median_travel_m": travel,
            **bar_verdict(error, travel, array)}


def bar_evaluator(env: SearchEnv, network, tasks: Task, key: jax.Array,
                  array: tuple[float, float]) -> Callable[[Any], dict]:
    """params -> the greedy policy of `network` with `params` against the bar, one compile for
    every call (`greedy_medians`).

    Args:
      env: the environment (the deployed stopping rule).
      network: the Q-network (`agents.search.dqn.QNetwork`).
      tasks, key: the bar's episodes (`bar_tasks`) and their keys' key (`BAR_KEY_SEED`).
      array: the array scan's (median error, median travel) on them (`array_medians`).
    Returns:
      params -> the policy's median error and travel (m) and its `bar_verdict`.
    """
    of = greedy_medians(env, network, tasks, key)
    return lambda params: bar_point(*of(params), array)
