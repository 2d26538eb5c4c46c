"""Soak: millions of auto-resetting search-environment steps, counting what must never happen.

    python benchmarks/soak.py --steps 10000000 --num-envs 8192 --out docs/benchmarks/soak_gpu.json
    python benchmarks/soak.py --steps 20000 --config configs/smoke.yaml --num-envs 128   # CPU

The steps are split evenly over every bank (every evaluation category, `data/eval_*.npz`,
and the training bank, `data/train.npz`) and two action sources: uniform random actions and the
greedy shipped policy (`--policy`). Each segment runs `--num-envs` environments through
`envs.search.auto_reset` (a new random episode of the bank whenever one ends) in jitted
`lax.scan` chunks of `--chunk` steps, and counts, on the device:

* `nonfinite_obs`, `nonfinite_reward`: steps whose observation or reward is not finite;
* `nonfinite_estimate`: steps whose position estimate, error or travel is not finite;
* `wrist_out_of_reach`: steps whose wrist lies outside the reach box (`workspace.reach_*`);
* `negative_travel`: steps whose travelled distance is negative or shrank within an episode.

All must be zero (`all_zero`). The JSON (`--out`) is rewritten atomically after every chunk
with the counts so far (`complete: false` until the last), so a run cut short keeps its result;
`steps_run` may exceed `--steps` by up to one call (`--num-envs` x `--chunk` steps) per
segment, and
`elapsed_s` / `steps_per_second` include the compiles (one per slot count: 16 and 35).
The environment is built from the policy's own config unless `--config` is given; `--set`
overrides either.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python benchmarks/soak.py` from any directory
    sys.path.insert(0, str(ROOT))

from agents.search.dqn import greedy_policy, load_policy  # noqa: E402
from envs.scenes import load_bank  # noqa: E402
from envs.search import OBS_SIZE, SearchEnv, auto_reset  # noqa: E402
from rfusion_jax.config import config_from_dict, config_hash, load_config, to_dict  # noqa: E402
from rfusion_jax.files import repo_relative, write_atomic  # noqa: E402

COUNTS = ("nonfinite_obs", "nonfinite_reward", "nonfinite_estimate", "wrist_out_of_reach",
          "negative_travel")
ACTIONS = ("random", "greedy")
REACH_TOL = 1e-5  # m: float32 rounding at the faces of the reach box


def default_banks() -> list[Path]:
    """The five evaluation categories and the training bank."""
    return sorted((ROOT / "data").glob("eval_*.npz")) + [ROOT / "data" / "train.npz"]


def step_counts(cfg, state, new_state, obs, reward, done, info) -> dict[str, jax.Array]:
    """The violations of one batched auto-reset step, each summed over environments.

    `state` is the state before the step, `new_state` after it (a fresh episode's where
    `done`); `info` is the finished or continuing episode's."""
    lo = jnp.asarray(cfg.workspace.reach_lower) - REACH_TOL
    hi = jnp.asarray(cfg.workspace.reach_upper) + REACH_TOL
    finite = lambda x: jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=1)  # noqa: E731
    out_of_reach = ~jnp.all((new_state.wrist >= lo) & (new_state.wrist <= hi), axis=1)
    shrank = ~done & (new_state.travelled < state.travelled)
    negative = (new_state.travelled < 0) | (info["travelled"] < 0) | shrank
    estimate_ok = finite(new_state.estimate) & jnp.isfinite(info["error"]) & \
        jnp.isfinite(info["travelled"])
    return {"nonfinite_obs": jnp.sum(~finite(obs)), "nonfinite_reward":
            jnp.sum(~jnp.isfinite(reward)), "nonfinite_estimate": jnp.sum(~estimate_ok),
            "wrist_out_of_reach": jnp.sum(out_of_reach), "negative_travel": jnp.sum(negative),
            "episodes": jnp.sum(done & ~state.done)}


def start_state(env: SearchEnv, tasks, num_envs: int):
    """`num_envs` finished blank states: `auto_reset`'s first step resets each onto a drawn
    episode, so the soak needs no compile beyond its chunk (and counts no episode for it)."""
    task = jax.tree.map(lambda x: x[:1], tasks)
    lo = jnp.asarray(env.cfg.workspace.reach_lower)[None]
    blank = jax.vmap(env.blank_state)(task, lo, jnp.zeros(1))
    state = jax.tree.map(lambda x: jnp.repeat(x, num_envs, axis=0), blank)
    return state.replace(done=jnp.ones(num_envs, bool)), jnp.zeros((num_envs, OBS_SIZE))


def make_chunk(env: SearchEnv, policy, num_envs: int, chunk: int):
    """`run(key, state, tasks, greedy) -> (state, counts)`: `chunk` auto-reset steps of every
    environment, actions from `policy` when `greedy` (traced: one compile for both sources),
    else uniform; each next episode is a uniformly drawn episode of `tasks`."""
    step = auto_reset(env)  # given num_envs next tasks: every finished episode restarts at once
    act = jax.vmap(policy)
    n_tasks = lambda tasks: jax.tree.leaves(tasks)[0].shape[0]  # noqa: E731

    def run(key, state, obs, tasks, greedy):
        def body(carry, k):
            state, obs = carry
            k_act, k_task, k_step = jax.random.split(k, 3)
            random = jax.random.randint(k_act, (num_envs,), 0, env.num_actions)
            action = jnp.where(greedy, act(obs), random).astype(jnp.int32)
            pick = jax.random.randint(k_task, (num_envs,), 0, n_tasks(tasks))
            nxt = jax.tree.map(lambda x: x[pick], tasks)
            new, obs2, reward, done, info, _ = step(k_step, state, action, nxt)
            return (new, obs2), step_counts(env.cfg, state, new, obs2, reward, done, info)
        (state, obs), counts = jax.lax.scan(body, (state, obs), jax.random.split(key, chunk))
        return state, obs, jax.tree.map(jnp.sum, counts)
    return jax.jit(run)


def segment_steps(total: int, segments: int, per_call: int) -> int:
    """Steps of each segment: an equal share of `total`, rounded up to whole calls."""
    return max(1, math.ceil(total / segments / per_call)) * per_call


def soak(cfg, policy, banks: list[Path], steps: int, num_envs: int, chunk: int, seed: int,
         report=None) -> dict:
    """Runs the soak (see the module docstring); `report(result)` after every chunk."""
    env = SearchEnv(cfg)
    per_call = num_envs * chunk
    per_segment = segment_steps(steps, len(banks) * len(ACTIONS), per_call)
    result = {"benchmark": "soak", "backend": jax.default_backend(),
              "device": str(jax.devices()[0]), "card": jax.devices()[0].device_kind,
              "config_hash": config_hash(cfg),
              "image": [cfg.camera.width, cfg.camera.height],
              "voxel_size_m": cfg.fusion.voxel_size, "num_envs": num_envs, "chunk": chunk,
              "seed": seed, "steps_requested": steps, "steps_run": 0, "segments": [],
              "totals": {k: 0 for k in (*COUNTS, "episodes")}, "all_zero": True,
              "complete": False, "elapsed_s": 0.0}
    t0 = time.perf_counter()
    runs = {}
    for b, path in enumerate(banks):
        bank = load_bank(path)
        tasks = bank.tasks(*bank.episodes())
        if bank.max_objects not in runs:  # one compile per slot count
            runs[bank.max_objects] = make_chunk(env, policy, num_envs, chunk)
        run = runs[bank.max_objects]
        for a, source in enumerate(ACTIONS):
            key = jax.random.fold_in(jax.random.PRNGKey(seed), 2 * b + a)
            state, obs = start_state(env, tasks, num_envs)
            seg = {"bank": repo_relative(path),
                   "category": bank.category, "actions": source, "steps": 0,
                   **{k: 0 for k in (*COUNTS, "episodes")}}
            result["segments"].append(seg)
            for call in range(per_segment // per_call):
                state, obs, counts = run(jax.random.fold_in(key, call), state, obs, tasks,
                                         source == "greedy")
                counts = {k: int(v) for k, v in jax.device_get(counts).items()}
                seg["steps"] += per_call
                result["steps_run"] += per_call
                for k, v in counts.items():
                    seg[k] += v
                    result["totals"][k] += v
                result["all_zero"] = all(result["totals"][k] == 0 for k in COUNTS)
                result["elapsed_s"] = round(time.perf_counter() - t0, 1)
                result["steps_per_second"] = round(result["steps_run"] / result["elapsed_s"])
                if report is not None:
                    report(result)
    result["complete"] = True
    if report is not None:
        report(result)
    return result


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000_000,
                    help="environment steps in all (default: %(default)s)")
    ap.add_argument("--num-envs", type=int, default=8192,
                    help="environments stepped together (default: %(default)s)")
    ap.add_argument("--chunk", type=int, default=16,
                    help="steps per jitted scan, between JSON updates (default: %(default)s)")
    ap.add_argument("--policy", type=Path, default=ROOT / "checkpoints" / "policy.msgpack",
                    help="the greedy policy (default: the shipped one)")
    ap.add_argument("--config", type=Path, help="config of the environment (default: the "
                    "policy's own)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a config value (repeatable)")
    ap.add_argument("--bank", type=Path, action="append",
                    help="bank (repeatable; default: every data/eval_*.npz and data/train.npz)")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    ap.add_argument("--out", type=Path, help="JSON file, rewritten after every chunk")
    args = ap.parse_args(argv)
    policy_cfg, network, params, _ = load_policy(args.policy)
    cfg = (load_config(args.config, args.overrides) if args.config is not None
           else config_from_dict(to_dict(policy_cfg), args.overrides))
    if SearchEnv(cfg).num_actions != network.num_actions:
        raise SystemExit(f"the policy has {network.num_actions} actions, this config "
                         f"{SearchEnv(cfg).num_actions}")

    def report(result):
        if args.out is not None:
            write_atomic(args.out, (json.dumps(result, indent=2) + "\n").encode())
        print(f"{result['steps_run']:,} steps, {result.get('steps_per_second', 0):,}/s, "
              f"violations {sum(result['totals'][k] for k in COUNTS)}", file=sys.stderr,
              flush=True)

    result = soak(cfg, greedy_policy(network, params), args.bank or default_banks(),
                  args.steps, args.num_envs, args.chunk, args.seed, report)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
