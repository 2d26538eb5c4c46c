"""The quality bar of issue 5 (point 4): a greedy policy against the 9-point array scan on every
`data/eval_*.npz` episode, paired keys.

The bar is met when the array's median travel is at least `TRAVEL_RATIO_BAR` times the policy's
and the policy's median error is within `ERROR_GAP_BAR` of the array's. `benchmarks/train.py`
and `rfusion sweep` check it with these functions.
"""

from __future__ import annotations

import jax
import numpy as np

from agents.search.baselines import array_scan
from agents.search.rollout import concatenate, evaluate, greedy_episode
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


def bar_point(env: SearchEnv, policy, tasks: Task, key: jax.Array,
              array: tuple[float, float]) -> dict:
    """A greedy policy against the bar.

    Args:
      env: the environment (the deployed stopping rule).
      policy: obs -> action (`greedy_policy`).
      tasks, key: the bar's episodes (`bar_tasks`) and their keys' key (`BAR_KEY_SEED`).
      array: the array scan's (median error, median travel) on them (`array_medians`).
    Returns:
      the policy's median error and travel (m) and its `bar_verdict`.
    """
    error, travel = medians(evaluate(env, greedy_episode(env, policy), tasks, key))
    return {"median_error_m": error, "median_travel_m": travel,
            **bar_verdict(error, travel, array)}
