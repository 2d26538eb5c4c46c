"""`rfusion eval`: every method on the evaluation banks, paired, and the figures of §9.

The methods of §9.2 (`build_methods`), the stopping rules of §8.2 applied after the fact
(`stop_index`, `at_stop`), the tag orientations of Table 1 (`with_tag_orientation`) and
`run_eval`, which writes `summary.json`, `episodes.npz` and the report.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agents.evaluation.models import model_summary
from agents.evaluation.paper import STOPPING_CRITERIA, TAG_ORIENTATIONS_DEG
from agents.search.rollout import (
    bank_episode_keys,
    concatenate,
    greedy_episode,
    paired,
    rollout,
    run_policy,
    sample_episodes,
    summary,
)
from envs.search import SearchEnv, SearchState, Task
from rfusion_jax.files import git_commit, repo_relative
from rfusion_jax.localize import should_stop


def stop_index(estimates: jax.Array, fresh: jax.Array, tol: float,
               consecutive: int) -> jax.Array:
    """The first vantage point (index into a `rollout` record) at which the (tol,
    consecutive×) rule of §8.2 fires, or the last one if it never does."""
    t = estimates.shape[0]
    pad = consecutive - 1
    est = jnp.concatenate([jnp.zeros((pad, 3)), estimates])
    ok = jnp.concatenate([jnp.zeros(pad, bool), fresh])
    fires = jax.vmap(lambda i: should_stop(
        jax.lax.dynamic_slice_in_dim(est, i, consecutive),
        jax.lax.dynamic_slice_in_dim(ok, i, consecutive), tol, consecutive))(jnp.arange(t))
    return jnp.where(jnp.any(fires), jnp.argmax(fires), t - 1)


def at_stop(steps: dict, tol: float, consecutive: int) -> dict:
    """The `rollout` record of one episode where the (tol, consecutive×) rule stops it."""
    i = stop_index(steps["estimate"], steps["fresh"], tol, consecutive)
    return jax.tree.map(lambda x: x[i], steps)


def with_tag_orientation(tasks: Task, degrees: float) -> Task:
    """The tasks with every tag lying flat at `degrees` from world x (Table 1: the angle to
    the antennas' polarization when the gripper starts at yaw 0)."""
    a = jnp.deg2rad(degrees)
    axis = jnp.array([jnp.cos(a), jnp.sin(a), 0.0])
    return tasks.replace(tag_axis=jnp.broadcast_to(axis, tasks.tag_axis.shape))


METHODS = ("rfusion", "array", "no_rl_vision", "rl_no_vision", "no_rotation", "random")


@dataclasses.dataclass(frozen=True)
class Method:
    """One evaluated method: its environment and its episode (key, task) -> final state."""

    env: SearchEnv
    episode: Callable[[jax.Array, Task], SearchState]


def build_methods(names, cfg, policy: Callable[[jax.Array], jax.Array] | None,
                  no_vision: tuple | None = None) -> dict[str, Method]:
    """name -> Method for `names` (a subset of METHODS). `cfg` is the main policy's config;
    `no_vision` is (cfg, policy) of the RF-only policy, needed for `rl_no_vision`."""
    from agents.search.baselines import array_scan, square_scan
    from rfusion_jax.config import config_from_dict, to_dict

    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {list(METHODS)}")
    env = SearchEnv(cfg)
    out = {}
    for m in names:
        if m in ("rfusion", "no_rotation") and policy is None:
            raise ValueError(f"method {m!r} needs --policy")
        if m == "rfusion":
            out[m] = Method(env, greedy_episode(env, policy))
        elif m == "no_rotation":  # §9.4: the gripper never turns to recover polarization
            e = SearchEnv(config_from_dict(to_dict(cfg), ("env.max_rotations=0",)))
            out[m] = Method(e, greedy_episode(e, policy))
        elif m == "array":
            out[m] = Method(env, lambda k, t: array_scan(env, k, t))
        elif m == "no_rl_vision":
            out[m] = Method(env, lambda k, t: square_scan(env, k, t))
        elif m == "rl_no_vision":
            if no_vision is None:
                raise ValueError("method 'rl_no_vision' needs --no-vision-policy")
            e = SearchEnv(no_vision[0])
            if e.cfg.env.use_vision or e.cfg.env.start_points != 3:
                raise ValueError("the no-vision policy's config must have env.use_vision=false "
                                 f"and env.start_points=3, got {e.cfg.env.use_vision} and "
                                 f"{e.cfg.env.start_points}")
            out[m] = Method(e, greedy_episode(e, no_vision[1]))
        else:  # random
            out[m] = Method(env, lambda k, t: run_policy(
                env, lambda key, obs: jax.random.randint(key, (), 0, env.num_actions), k, t))
    return out


def run_eval(policy_path, bank_paths, methods, seed: int, out_dir,
             overrides: tuple[str, ...] = (), no_vision_policy=None,
             orientation_scenes: int = 20, episodes: int | None = None,
             progress: Callable[[str], None] | None = None,
             compare_model: str | None = None, compare_policy=None) -> dict:
    """Every method on every episode of the banks (or on `episodes` of each, drawn with
    `sample_episodes`), paired; the figures and the report.

    The environments are built from the policies' own configs (plus dotted `overrides`).
    Per bank, episode i of every method shares scene, start pose and noise key. With
    `rfusion` it also rolls RFusion out without its stopping rule (Fig. 8, Fig. 9); with
    `rfusion` and `no_rotation`, Table 1 on the first `orientation_scenes` scenes of each
    bank, tags flat at each orientation and the gripper starting at yaw 0. Writes
    `summary.json`, `episodes.npz`, the figures' JSON and PNG, `report.json` and `report.md`
    under `out_dir`; returns `summary.json`'s content.

    Args:
      policy_path: the search policy file (`agents.search.dqn.load_policy`); required.
      bank_paths: evaluation scene banks (`.npz`, `envs.scenes.load_bank`).
      methods: names from `METHODS` (§9.2) to run.
      seed: seed of the episode keys (`bank_episode_keys`) and of `sample_episodes`.
      out_dir: directory the files are written to (created).
      overrides: dotted KEY=VALUE overrides applied to the policies' configs.
      no_vision_policy: the policy file of 'rl_no_vision' (§9.2b), needed with that method.
      orientation_scenes: scenes per bank for Table 1 (0: none).
      episodes: episodes drawn per bank; None: every scene.
      progress: called with one-line progress messages, or None.
      compare_model: a second `rf.model` (issue 17): the same banks, episodes, keys and
        methods evaluated again with rf.model switched to it, into `out_dir/<model>/` (its own
        files and report), and `report.md` sets the two models side by side; None: one model.
      compare_policy: the search policy file of the compared model (the policy trained on
        it); None: `policy_path` again. Only with `compare_model`.

    Returns:
      summary.json's dict: "methods" (per-method `summary` and `models.model_summary`: errors
      and travel in m, success rate, re-reads, the Cramér-Rao bound and efficiency), "bank",
      "commit", "config_hash", "rf_model", "seed", "policy", "policy_iteration",
      "no_vision_policy", "episodes_per_bank", "overrides", and with `compare_model`
      "compare" ({"model", "dir", "policy"}).
    """
    from pathlib import Path

    from agents.evaluation.report import render_report
    from agents.search.dqn import load_policy
    from rfusion_jax.config import config_from_dict, to_dict
    from rfusion_jax.files import write_atomic

    if compare_model is None:
        if compare_policy is not None:
            raise ValueError("--compare-policy needs --compare-model (the model it was trained "
                             "on)")
        return _run_one(policy_path, bank_paths, methods, seed, out_dir, overrides,
                        no_vision_policy, orientation_scenes, episodes, progress)
    if policy_path is None:
        raise ValueError("give --policy: the environment is built from its config")
    model = config_from_dict(to_dict(load_policy(policy_path)[0]), overrides).rf.model
    if compare_model == model:
        raise ValueError(f"--compare-model {compare_model}: the policy's config with the "
                         f"overrides already has rf.model = {model}; compare another model")
    switched = tuple(overrides) + (f"rf.model={compare_model}",)
    config_from_dict(to_dict(load_policy(compare_policy or policy_path)[0]), switched)
    say = progress or (lambda msg: None)
    result = _run_one(policy_path, bank_paths, methods, seed, out_dir, overrides,
                      no_vision_policy, orientation_scenes, episodes,
                      lambda msg: say(f"[{model}] {msg}"))
    _run_one(compare_policy or policy_path, bank_paths, methods, seed,
             Path(out_dir) / compare_model, switched, no_vision_policy, orientation_scenes,
             episodes, lambda msg: say(f"[{compare_model}] {msg}"))
    result["compare"] = {"model": compare_model, "dir": compare_model,
                         "policy": repo_relative(compare_policy or policy_path)}
    out = Path(out_dir)
    write_atomic(out / "summary.json", (json.dumps(result, indent=2) + "\n").encode())
    write_atomic(out / "report.md", render_report(out).encode())
    return result


def _run_one(policy_path, bank_paths, methods, seed: int, out_dir, overrides, no_vision_policy,
             orientation_scenes: int, episodes: int | None,
             progress: Callable[[str], None] | None) -> dict:
    """`run_eval` under one model: every file under `out_dir`; summary.json's dict."""
    from pathlib import Path

    from agents.evaluation.report import write_report
    from agents.search.dqn import greedy_policy, load_policy
    from envs.scenes import load_bank
    from rfusion_jax.config import config_from_dict, config_hash, to_dict
    from rfusion_jax.files import write_atomic, write_npz_atomic

    say = progress or (lambda msg: None)
    if policy_path is None:
        raise ValueError("give --policy: the environment is built from its config")
    cfg, network, params, header = load_policy(policy_path)
    cfg = config_from_dict(to_dict(cfg), overrides)
    policy = greedy_policy(network, params)
    no_vision = None
    if "rl_no_vision" in methods:
        if no_vision_policy is None:
            raise ValueError("method 'rl_no_vision' needs --no-vision-policy")
        nv_cfg, nv_net, nv_params, _ = load_policy(no_vision_policy)
        # §9.2b: "the stopping criteria in this implementation is the same as RFusion"
        same_rule = (f"localize.stop_tol={cfg.localize.stop_tol}",
                     f"localize.stop_consecutive={cfg.localize.stop_consecutive}")
        no_vision = (config_from_dict(to_dict(nv_cfg), same_rule + tuple(overrides)),
                     greedy_policy(nv_net, nv_params))
    built = build_methods(methods, cfg, policy, no_vision)
    banks = [load_bank(p) for p in bank_paths]
    # All banks in one batch (one compile per method); bank b's episode i has key
    # fold_in(fold_in(seed, b), i) for every method.
    per_bank = [sample_episodes(bank.tasks(*bank.episodes()), episodes, seed) for bank in banks]
    bank_keys = [bank_episode_keys(seed, b, len(t.tag))
                 for b, t in enumerate(per_bank)]
    tasks, keys = concatenate(per_bank), jnp.concatenate(bank_keys)
    categories = np.concatenate([np.full(len(t.tag), bank.category, dtype=object)
                                 for bank, t in zip(banks, per_bank)])
    bank_index = np.concatenate([np.full(len(t.tag), b) for b, t in enumerate(per_bank)])
    infos = {}
    for m, method in built.items():
        say(f"{m} on {len(keys)} episodes")
        infos[m] = paired(lambda k, t, e=method.env, f=method.episode: e.info(f(k, t)),
                          tasks, keys)
    steps = stopped = oriented = None
    if "rfusion" in built:
        say("rfusion without its stopping rule (Fig. 8, Fig. 9)")
        env = built["rfusion"].env
        steps = paired(lambda k, t: rollout(env, lambda _, o: policy(o), k, t,
                                            stopping_rule=False)[1], tasks, keys)
        stopped = {c: jax.tree.map(np.asarray, jax.vmap(lambda s, c=c: at_stop(s, *c))(steps))
                   for c in STOPPING_CRITERIA}
    if "rfusion" in built and "no_rotation" in built and orientation_scenes > 0:
        few = concatenate([jax.tree.map(lambda x: x[:orientation_scenes], t)
                           for t in per_bank])
        few_keys = jnp.concatenate([k[:orientation_scenes] for k in bank_keys])
        n = len(few_keys)
        all_deg = concatenate([with_tag_orientation(few, d) for d in TAG_ORIENTATIONS_DEG])
        oriented = {}
        for m in ("rfusion", "no_rotation"):
            say(f"{m} at {len(TAG_ORIENTATIONS_DEG)} tag orientations (Table 1)")
            e = SearchEnv(config_from_dict(to_dict(built[m].env.cfg),
                                           ("env.start_yaw_max_deg=0",)))
            info = paired(lambda k, t, e=e, f=greedy_episode(e, policy): e.info(f(k, t)),
                          all_deg, jnp.tile(few_keys, (len(TAG_ORIENTATIONS_DEG), 1)))
            oriented[m] = {d: jax.tree.map(lambda x, i=i: x[i * n:(i + 1) * n], info)
                           for i, d in enumerate(TAG_ORIENTATIONS_DEG)}
    result = {"methods": {m: {**summary(info), **model_summary(info)}
                          for m, info in infos.items()},
              "bank": [{"path": repo_relative(p), "category": bk.category, "scenes": bk.num_scenes,
                        "seed": bk.header["seed"],
                        "generator_version": bk.header["generator_version"]}
                       for p, bk in zip(bank_paths, banks)],
              "commit": git_commit(), "config_hash": config_hash(cfg),
              "rf_model": cfg.rf.model, "seed": seed,
              "policy": repo_relative(policy_path),
              "policy_iteration": header.get("iteration"),
              "no_vision_policy": (None if no_vision_policy is None
                                   else repo_relative(no_vision_policy)),
              "episodes_per_bank": episodes, "overrides": list(overrides)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "summary.json", (json.dumps(result, indent=2) + "\n").encode())
    arrays = {f"{m}.{k}": v for m, info in infos.items() for k, v in info.items()}
    arrays["bank_index"] = bank_index  # episode i's bank: summary.json's "bank"[bank_index[i]]
    if steps is not None:
        arrays.update({f"rfusion_steps.{k}": v for k, v in steps.items()})
    write_npz_atomic(out / "episodes.npz", arrays)
    say("figures and report")
    write_report(out, infos, steps, stopped, oriented, categories.astype(str))
    return result
