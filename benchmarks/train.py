"""Training throughput and time to the quality bar of issue 5.

    python benchmarks/train.py [--config configs/train.yaml] [--set KEY=VALUE ...]
                               [--iterations 200] [--out FILE]
    python benchmarks/train.py --to-bar [--check-interval 500] [--stop-at-bar]
                               [--confirm-seeds 2,3] [--save-policy FILE] [--save-holding FILE]
                               [--save-last FILE] [--out FILE]
    python benchmarks/train.py --policy checkpoints/policy.msgpack [--confirm-seeds 2,3]
                               [--out FILE]

Throughput: compile time of `init` and of one chunk of `--iterations` training iterations
(jit of the whole scan: acting, auto-resetting environments, replay, updates), then the
environment steps per second of a second, compiled chunk (warm, blocked on the result).

With `--to-bar` it instead trains from scratch the config's `train.iterations` in chunks of
`--check-interval` and, after each chunk, evaluates the greedy policy against the 9-point array
scan on every episode of the five Fig. 7 banks `data/eval_{category}.npz` (paired keys): the bar
is met when the array's median travel is at least 1.9x the policy's and the policy's median
error is within 0.5 cm of the array's. Its four programs (init, a chunk, the greedy check, the
array scan) compile side by side in threads, and training starts as soon as the first two are
ready. It reports the first iteration and the wall time at which the bar was met, or null; wall
times count from this script's start, imports and compilation included. With `--confirm-seeds`,
every check also runs the same episodes under those seeds' keys (other start poses and noise;
`agents.search.bar.draws`, one program for all draws), and a policy *holds* when it meets the
bar on every draw: the bar's own draw alone can be passed by luck, which checking every 500
iterations makes likelier.

With `--policy FILE` it only checks a saved policy against the bar on the same episodes and
keys (no training, no timing). Prints one JSON object (and writes it to `--out`).
"""

# ruff: noqa: E402 (the clock starts before the imports)
import time

START = time.perf_counter()  # --to-bar's wall times count from here: imports, compiles, all

import argparse
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax

from agents.search.bar import (
    BAR_KEY_SEED,
    array_medians,
    bar_evaluator,
    bar_points,
    bar_tasks,
    greedy_medians,
)
from agents.search.baselines import require_array_scan
from agents.search.dqn import load_policy, make_train, save_policy
from envs.scenes import load_bank
from envs.search import SearchEnv
from rfusion_jax.config import config_hash, load_config
from rfusion_jax.files import git_commit, repo_relative

ROOT = Path(__file__).resolve().parents[1]
OUTPUT_FLAGS = ("--out", "--save-policy", "--save-holding", "--save-last")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs/train.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--iterations", type=int, default=200, help="iterations per timed chunk")
    ap.add_argument("--to-bar", action="store_true", help="train to the issue-5 bar")
    ap.add_argument("--check-interval", type=int, default=500,
                    help="with --to-bar: iterations between checks against the bar")
    ap.add_argument("--policy", type=Path, help="only check this saved policy against the bar")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--save-policy", type=Path,
                    help="with --to-bar: write the first policy that meets the bar here")
    ap.add_argument("--save-holding", type=Path,
                    help="with --to-bar --confirm-seeds: write the first policy that meets the "
                         "bar on every draw here")
    ap.add_argument("--confirm-seeds", type=_seeds, default=(),
                    help="comma-separated seeds of further draws of the bar's episodes")
    ap.add_argument("--save-last", type=Path,
                    help="with --to-bar: write the policy of the last chunk trained here")
    ap.add_argument("--stop-at-bar", action="store_true",
                    help="with --to-bar: stop at the first chunk that meets the bar")
    args = ap.parse_args(argv)
    if args.policy:
        return _emit(check_policy(args.policy, args.confirm_seeds), args.out)
    cfg = load_config(args.config, args.overrides)
    bank = load_bank(ROOT / "data/train.npz")
    train = make_train(cfg, bank.tasks(*bank.episodes()))
    key = jax.random.PRNGKey(args.seed)
    head = {"command": _command(argv or sys.argv[1:]), "commit": git_commit(),
            "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
            "jax": jax.__version__, "config": repo_relative(args.config),
            "overrides": args.overrides, "config_hash": config_hash(cfg),
            "num_envs": cfg.train.num_envs,
            "updates_per_iteration": cfg.train.updates_per_iteration}
    if args.to_bar:
        if args.check_interval < 1 or cfg.train.iterations % args.check_interval:
            raise SystemExit(f"--check-interval {args.check_interval}: must be at least 1 and "
                             f"divide train.iterations = {cfg.train.iterations}")
        if args.save_holding and not args.confirm_seeds:
            raise SystemExit("--save-holding: needs --confirm-seeds (the draws to hold on)")
        return _emit({**head, **to_bar(cfg, train, key, args.check_interval, args.save_policy,
                                       args.stop_at_bar, args.save_last, args.confirm_seeds,
                                       args.save_holding)}, args.out)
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
    return _emit({**head, "init_compile_s": round(init_compile, 2),
              "chunk_compile_s": round(chunk_compile, 2), "chunk_iterations": n,
              "env_steps_per_s": round(n * cfg.train.num_envs / seconds, 1),
              "iterations_per_s": round(n / seconds, 2)}, args.out)


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not comma-separated integers") from None
    if BAR_KEY_SEED in seeds or len(set(seeds)) < len(seeds):
        raise argparse.ArgumentTypeError(
            f"{text!r}: the seeds must differ from each other and from the bar's {BAR_KEY_SEED}")
    return seeds


def _command(argv) -> str:
    """This run's command line, with its output files written as FILE (no machine's paths)."""
    out = [a if i == 0 or argv[i - 1] not in OUTPUT_FLAGS else "FILE" for i, a in enumerate(argv)]
    return " ".join(["python", "benchmarks/train.py", *out])


def _emit(result: dict, out: Path | None) -> dict:
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        out.write_text(text + "\n")
    return result


def check_policy(path: Path, confirm_seeds: tuple[int, ...] = ()) -> dict:
    """A saved policy against the bar, in the environment of its own config, on the bar's draw
    and on each of `confirm_seeds`."""
    cfg, network, params, header = load_policy(path)
    env, tasks, seeds = SearchEnv(cfg), bar_tasks(), (BAR_KEY_SEED, *confirm_seeds)
    array = array_medians(env, tasks, seeds)
    return {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
            "policy": repo_relative(path), "policy_iteration": header.get("iteration"),
            "config_hash": config_hash(cfg), "seeds": seeds, **_array_fields(array),
            **bar_evaluator(env, network, tasks, array, seeds)(params)}


def _array_fields(array: list[tuple[float, float]]) -> dict:
    """The array scan's medians on the bar's draw, and on every draw where there are more."""
    out = {"array_median_error_m": array[0][0], "array_median_travel_m": array[0][1]}
    return out if len(array) == 1 else {**out, "array_by_draw": array}


def to_bar(cfg, train, key, check_interval: int, save_to: Path | None = None,
           stop_at_bar: bool = False, save_last: Path | None = None,
           confirm_seeds: tuple[int, ...] = (), save_holding: Path | None = None) -> dict:
    """Train from scratch in chunks of `check_interval` iterations; check the greedy policy
    against the array scan after each, on the bar's draw and on each of `confirm_seeds`; the
    first policy that meets the bar (on its own draw) is written to `save_to` (if given), and
    training ends there if `stop_at_bar`; the first that holds on every draw is written to
    `save_holding`, and the last chunk's policy to `save_last` (if given)."""
    require_array_scan(cfg)  # refused before the compiles, not after them
    tasks, seeds = bar_tasks(), (BAR_KEY_SEED, *confirm_seeds)
    env = SearchEnv(cfg)  # the deployed stopping rule, `localize.stop_*`
    like = jax.eval_shape(train.init, key)
    pool = ThreadPoolExecutor(4)
    ready = {}  # program -> seconds since START at which it was compiled (and run, for "array")

    def job(name, fn, *args):
        def done():
            out = fn(*args)
            ready[name] = round(time.perf_counter() - START, 1)
            return out
        return pool.submit(done)
    init = job("init", lambda: jax.jit(train.init).lower(key).compile())
    run = job("chunk", lambda: jax.jit(train.run, static_argnums=1).lower(like, check_interval)
              .compile())
    medians_of = job("check", greedy_medians, env, train.network, tasks, seeds, like.params)
    array = job("array", array_medians, env, tasks, seeds)
    carry, run = init.result()(key), run.result()
    curve, met, held = [], None, None
    for it in range(check_interval, cfg.train.iterations + 1, check_interval):
        carry, _ = jax.block_until_ready(run(carry))
        point = bar_points(medians_of.result()(carry.params), array.result())
        curve.append({"iteration": it, "wall_s": round(time.perf_counter() - START, 1), **point})
        print(json.dumps(curve[-1]), file=sys.stderr, flush=True)  # survives a timeout
        extra = {"trained_by": "benchmarks/train.py --to-bar", "bar": curve[-1]}
        if point["bar_met"] and met is None:
            met = curve[-1]
            if save_to:
                save_policy(save_to, train.network, carry.params, cfg, it, extra)
        if point.get("holds") and held is None:
            held = curve[-1]
            if save_holding:
                save_policy(save_holding, train.network, carry.params, cfg, it, extra)
        if stop_at_bar and met is not None:
            break
    if save_last:
        save_policy(save_last, train.network, carry.params, cfg, it, extra)
    pool.shutdown()
    return {"check_interval": check_interval, "seeds": seeds, "ready_at_s": ready,
            **_array_fields(array.result()), "curve": curve, "bar_met_at": met,
            **({"holds_at": held} if confirm_seeds else {})}


if __name__ == "__main__":
    main()
