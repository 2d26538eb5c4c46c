"""The quality bar of issue 5 (point 4): a greedy policy against the 9-point array scan on every
episode of the five Fig. 7 evaluation banks (`data/eval_{category}.npz`), paired keys.

The bar is met when the array's median travel is at least `TRAVEL_RATIO_BAR` times the policy's
and the policy's median error is within `ERROR_GAP_BAR` of the array's. `benchmarks/train.py`
and `rfusion sweep` check it with these functions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from agents.search.baselines import array_scan
from agents.search.rollout import concatenate, episode_keys, greedy_infos, paired
from envs.scenes import CATEGORIES, load_bank
from envs.search import SearchEnv, Task
from rfusion_jax.files import REPO_ROOT

TRAVEL_RATIO_BAR, ERROR_GAP_BAR = 1.9, 0.005  # issue 5, point 4
BAR_KEY_SEED = 1  # the episodes' keys: episode_keys(PRNGKey(1), n)


def bar_tasks(per_bank: int | None = None) -> Task:
    """Every episode of the five Fig. 7 banks `data/eval_{category}.npz`, in name order (the
    banks and order of the report's search rows; the buried banks are retrieval's, not the
    bar's); with `per_bank`, only the first `per_bank` episodes of each."""
    if per_bank is not None and per_bank < 1:
        raise ValueError(f"episodes per bank = {per_bank}: must be at least 1")
    banks = [load_bank(REPO_ROOT / "data" / f"eval_{c}.npz") for c in sorted(CATEGORIES)]
    return concatenate([b.tasks(*(x[:per_bank] for x in b.episodes())) for b in banks])


def medians(info: dict) -> tuple[float, float]:
    """(median error, median travel) of per-episode `env.info`, metres."""
    return float(np.median(info["error"])), float(np.median(info["travelled"]))


def draws(tasks: Task, seeds: Sequence[int]) -> tuple[Task, jax.Array]:
    """The bar's episodes once per seed, for one program to run them all: `tasks` repeated
    `len(seeds)` times, draw d's episode keys `episode_keys(PRNGKey(seeds[d]), n)`. Methods run
    on the same draw share scenes, start poses and noise; draws differ in poses and noise."""
    n = jax.tree.leaves(tasks)[0].shape[0]
    keys = jnp.concatenate([episode_keys(jax.random.PRNGKey(s), n) for s in seeds])
    return jax.tree.map(lambda x: np.concatenate([x] * len(seeds)), tasks), keys


def draw_medians(info: dict, count: int) -> list[tuple[float, float]]:
    """`medians` of each of the `count` draws that per-episode `info` holds in turn (`draws`)."""
    n = len(info["error"]) // count
    return [medians(jax.tree.map(lambda x, d=d: x[d * n:(d + 1) * n], info))
            for d in range(count)]


def array_medians(env: SearchEnv, tasks: Task,
                  seeds: Sequence[int] = (BAR_KEY_SEED,)) -> list[tuple[float, float]]:
    """The 9-point array scan's median error and travel on the bar's episodes, per draw."""
    all_tasks, keys = draws(tasks, seeds)
    info = paired(lambda k, t: env.info(array_scan(env, k, t)), all_tasks, keys)
    return draw_medians(info, len(seeds))


def bar_verdict(error: float, travel: float, array: tuple[float, float]) -> dict:
    """A policy's median `error` and `travel` against the array scan's `array` (median error,
    median travel): the travel ratio, the error gap (m) and whether the bar is met."""
    ratio, gap = array[1] / travel, error - array[0]
    return {"travel_ratio": ratio, "error_gap_m": gap,
            "bar_met": bool(ratio >= TRAVEL_RATIO_BAR and gap <= ERROR_GAP_BAR)}


def greedy_medians(env: SearchEnv, network, tasks: Task, seeds: Sequence[int] = (BAR_KEY_SEED,),
                   params_like=None) -> Callable[[Any], list[tuple[float, float]]]:
    """params -> per draw (`draws` of `seeds`), (median error, median travel) (m) of the greedy
    policy of `network` with `params` on `tasks`: one compiled program for every call (the
    parameters, keys and episodes are its arguments, not constants), so checking a policy
    after each chunk of training costs no compile. Given `params_like` (the parameters or
    their shapes), it is compiled here, ahead of the first call (in a thread beside other
    compiles, say)."""
    all_tasks, keys = draws(tasks, seeds)
    infos = jax.jit(lambda params, keys, tasks: greedy_infos(env, network, params, keys, tasks))
    if params_like is not None:
        infos = infos.lower(params_like, keys, all_tasks).compile()
    return lambda params: draw_medians(jax.tree.map(np.asarray, infos(params, keys, all_tasks)),
                                       len(seeds))


def bar_point(error: float, travel: float, array: tuple[float, float]) -> dict:
    """A policy's median `error` and `travel` (m) with its `bar_verdict` against `array`."""
    return {"median_error_m": error, "median_travel_m": travel,
            **bar_verdict(error, travel, array)}


def bar_points(medians_by_draw: list[tuple[float, float]],
               array_by_draw: list[tuple[float, float]]) -> dict:
    """The first draw's `bar_point` (the bar's own draw), and with more draws, every draw's
    point under `draws` and `holds`: whether the bar is met on every draw."""
    points = [bar_point(*m, a) for m, a in zip(medians_by_draw, array_by_draw, strict=True)]
    if len(points) == 1:
        return points[0]
    return {**points[0], "draws": points, "holds": all(p["bar_met"] for p in points)}


def bar_evaluator(env: SearchEnv, network, tasks: Task, array: list[tuple[float, float]],
                  seeds: Sequence[int] = (BAR_KEY_SEED,)) -> Callable[[Any], dict]:
    """params -> the greedy policy of `network` with `params` against the bar, one compile for
    every call (`greedy_medians`).

    Args:
      env: the environment (the deployed stopping rule).
      network: the Q-network (`agents.search.dqn.QNetwork`).
      tasks: the bar's episodes (`bar_tasks`).
      array: the array scan's (median error, median travel) on them, per draw
        (`array_medians` of the same `seeds`).
      seeds: the draws' keys' seeds; the first is the bar's own (`BAR_KEY_SEED`).
    Returns:
      params -> `bar_points`: the policy's median error and travel (m) and its `bar_verdict`.
    """
    of = greedy_medians(env, network, tasks, seeds)
    return lambda params: bar_points(of(params), array)
