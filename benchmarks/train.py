"""Training throughput and time to the quality bar of issue 5.

    python benchmarks/train.py [--config configs/train.yaml] [--set KEY=VALUE ...]
                               [--iterations 200] [--to-bar [--stop-at-bar]] [--out FILE]
    python benchmarks/train.py --policy checkpoints/policy.msgpack [--out FILE]

Throughput: compile time of `init` and of one chunk of `--iterations` training iterations
(jit of the whole scan: acting, auto-resetting environments, replay, updates), then the
environment steps per second of a second, compiled chunk (warm, blocked on the result).

With `--to-bar` it then trains the config's `train.iterations` in chunks of
`train.checkpoint_interval` and, after each chunk, evaluates the greedy policy and the 9-point
array scan on every `data/eval_*.npz` episode (paired keys): the bar is met when the array's
median travel is at least 1.9x the policy's and the policy's median error is within 0.5 cm of
the array's. It reports the first iteration and the wall time (compilation included) at which
the bar was met, or null. With `--policy FILE` it only checks a saved policy against the bar on
the same episodes and keys (no training, no timing). Prints one JSON object (and writes it to
`--out`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from agents.search.bar import BAR_KEY_SEED, array_medians, bar_evaluator, bar_tasks
from agents.search.dqn import load_policy, make_train, save_policy
from envs.scenes import load_bank
from envs.search import SearchEnv
from rfusion_jax.config import config_hash, load_config
from rfusion_jax.files import repo_relative

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs/train.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--iterations", type=int, default=200, help="iterations per timed chunk")
    ap.add_argument("--to-bar", action="store_true", help="train to the issue-5 bar")
    ap.add_argument("--policy", type=Path, help="only check this saved policy against the bar")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--save-policy", type=Path,
                    help="with --to-bar: write the first policy that meets the bar here")
    ap.add_argument("--stop-at-bar", action="store_true",
                    help="with --to-bar: stop at the first chunk that meets the bar")
    args = ap.parse_args(argv)
    if args.policy:
        return _emit(check_policy(args.policy), args.out)
    cfg = load_config(args.config, args.overrides)
    bank = load_bank(ROOT / "data/train.npz")
    train = make_train(cfg, bank.tasks(*bank.episodes()))
    key = jax.random.PRNGKey(args.seed)
    start = time.perf_counter()
    init = jax.jit(train.init).lower(key).compile()
    init_compile = time.perf_counter() - start
    carry = jax.block_until_ready(init(key))
    n = args.iterations
    t0 = time.perf_counter()
    run = jax.jit(train.run, static_argnums=1).lower(carry, n).compile()
    chunk_compile = time.perf_counter() - t0
    carry, _ = jax.block_until_ready(run(carry))  # warm-up chunk
    t0 = time.perf_counter()
    carry, _ = jax.block_until_ready(run(carry))
    seconds = time.perf_counter() - t0
    result = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
              "config": repo_relative(args.config), "overrides": args.overrides,
              "config_hash": config_hash(cfg), "num_envs": cfg.train.num_envs,
              "updates_per_iteration": cfg.train.updates_per_iteration,
              "init_compile_s": round(init_compile, 2),
              "chunk_compile_s": round(chunk_compile, 2), "chunk_iterations": n,
              "env_steps_per_s": round(n * cfg.train.num_envs / seconds, 1),
              "iterations_per_s": round(n / seconds, 2)}
    if args.to_bar:
        result.update(to_bar(cfg, train, key, start, args.save_policy, args.stop_at_bar))
    return _emit(result, args.out)


def _emit(result: dict, out: Path | None) -> dict:
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        out.write_text(text + "\n")
    return result


def check_policy(path: Path) -> dict:
    """A saved policy against the bar, in the environment of its own config."""
    cfg, network, params, header = load_policy(path)
    env, tasks, k_eval = SearchEnv(cfg), bar_tasks(), jax.random.PRNGKey(BAR_KEY_SEED)
    array = array_medians(env, tasks, k_eval)
    return {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
            "policy": repo_relative(path), "policy_iteration": header.get("iteration"),
            "config_hash": config_hash(cfg), "array_median_error_m": array[0],
            "array_median_travel_m": array[1],
            **bar_evaluator(env, network, tasks, k_eval, array)(params)}


def to_bar(cfg, train, key, start: float, save_to: Path | None = None,
           stop_at_bar: bool = False) -> dict:
    """Train from scratch in chunks; evaluate against the array scan after each; the first
    policy that meets the bar is written to `save_to` (if given), and training ends there if
    `stop_at_bar`."""
    tasks, k_eval = bar_tasks(), jax.random.PRNGKey(BAR_KEY_SEED)
    env = SearchEnv(cfg)  # the deployed stopping rule, `localize.stop_*`
    array = array_medians(env, tasks, k_eval)
    chunk = cfg.train.checkpoint_interval
    run = jax.jit(train.run, static_argnums=1)
    point_of = bar_evaluator(env, train.network, tasks, k_eval, array)
    carry, curve, met = jax.jit(train.init)(key), [], None
    for it in range(chunk, cfg.train.iterations + 1, chunk):
        carry, _ = jax.block_until_ready(run(carry, chunk))
        point = point_of(carry.params)
        curve.append({"iteration": it, "wall_s": round(time.perf_counter() - start, 1), **point})
        print(json.dumps(curve[-1]), file=sys.stderr, flush=True)  # survives a timeout
        if point["bar_met"] and met is None:
            met = curve[-1]
            if save_to:
                save_policy(save_to, train.network, carry.params, cfg, it,
                            {"trained_by": "benchmarks/train.py --to-bar", "bar": met})
            if stop_at_bar:
                break
    return {"array_median_error_m": array[0], "array_median_travel_m": array[1],
            "curve": curve, "bar_met_at": met}


if __name__ == "__main__":
    main()
