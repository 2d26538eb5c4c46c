"""Evaluation of a policy on a scene bank: paired episodes, ground-truth metrics (§7, §9)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.search import SearchEnv, SearchState, Task


def run_policy(env: SearchEnv, policy: Callable[[jax.Array, jax.Array], jax.Array],
               key: jax.Array, task: Task) -> SearchState:
    """One episode of `policy` (key, obs -> action) from reset until done."""
    k_reset, k_run = jax.random.split(key)
    state, obs = env.reset(k_reset, task)

    def body(carry, k):
        state, obs = carry
        k_act, k_step = jax.random.split(k)
        state, obs, *_ = env.step(k_step, state, policy(k_act, obs))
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


def method_episodes(env: SearchEnv, policy: Callable[[jax.Array], jax.Array] | None) -> dict:
    """name -> episode(key, task) for every method this module runs."""
    from agents.baselines import array_scan

    def random_policy(key, obs):
        return jax.random.randint(key, (), 0, env.num_actions)

    methods = {"array": lambda k, t: array_scan(env, k, t),
               "random": lambda k, t: run_policy(env, random_policy, k, t)}
    if policy is not None:
        methods["rfusion"] = lambda k, t: run_policy(env, lambda _, obs: policy(obs), k, t)
    return methods


def run_eval(policy_path, bank_paths, methods, seed: int, out_dir,
             overrides: tuple[str, ...] = ()) -> dict:
    """Every method on every episode of the banks, paired, with the environment built from the
    policy's own config (plus dotted `overrides`); writes and returns `summary.json`'s
    content."""
    import json
    import subprocess
    from pathlib import Path

    from agents.dqn import greedy_policy, load_policy
    from envs.scenes import load_bank
    from rfusion_jax.config import config_from_dict, config_hash, to_dict

    cfg, network, params, header = load_policy(policy_path)
    cfg = config_from_dict(to_dict(cfg), overrides)
    env = SearchEnv(cfg)
    episodes = method_episodes(env, greedy_policy(network, params))
    unknown = [m for m in methods if m not in episodes]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {sorted(episodes)}")
    per_method = {m: [] for m in methods}
    banks = []
    for b, path in enumerate(bank_paths):
        bank = load_bank(path)
        banks.append({"path": str(path), "category": bank.category,
                      "scenes": bank.num_scenes})
        tasks = bank.tasks(*bank.episodes())
        key = jax.random.fold_in(jax.random.PRNGKey(seed), b)
        for m in methods:
            per_method[m].append(evaluate(env, episodes[m], tasks, key))
    joined = {m: jax.tree.map(lambda *x: np.concatenate(x), *infos)
              for m, infos in per_method.items()}
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except OSError:
        commit = ""
    result = {"methods": {m: summary(info) for m, info in joined.items()}, "bank": banks,
              "commit": commit, "config_hash": config_hash(cfg), "seed": seed,
              "policy": str(policy_path), "policy_iteration": header.get("iteration"),
              "overrides": list(overrides)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    np.savez_compressed(out / "episodes.npz", **{f"{m}.{k}": v for m, info in joined.items()
                                                 for k, v in info.items()})
    return result
