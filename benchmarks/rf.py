"""Cost of a reading under both models (`rf.model: gaussian | channel`) and what each costs the
search step.

    python benchmarks/rf.py [--readings 4096] [--batch 8] [--steps 20] [--out FILE]

`readings`: `rfusion_jax.channel.sample_reading` as `jit(vmap(...))` over `--readings` (task,
antenna pose) pairs of the shipped LOS bank (best of `--repeats` calls after a warm-up):
readings per second and XLA's cost analysis (flops per reading). `step`: `SearchEnv.step` as
`jit(vmap(...))` at a small batch (`--batch`, the default config), steps per second under
each model, and their ratio (issue 17 allows the channel model at most a 10% loss); compile
times of each step are reported too. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.scenes.banks import load_bank
from envs.search import SearchEnv, antennas
from rfusion_jax.channel import sample_reading
from rfusion_jax.config import load_config
from rfusion_jax.files import write_atomic

ROOT = Path(__file__).resolve().parents[1]


def _best(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def readings_case(cfg, bank, n, repeats, seed):
    rng = np.random.default_rng(seed)
    tasks = bank.tasks(rng.integers(0, bank.num_scenes, n))
    lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
    wrist = jnp.asarray(rng.uniform(lo, hi, (n, 3)), jnp.float32)
    yaw = jnp.asarray(rng.uniform(0, np.pi, n), jnp.float32)

    def one(key, task, w, y):
        tx, rx, axis = antennas(cfg, w, y)
        return sample_reading(key, task.tag, tx, rx, task.tag_axis, axis, task.scene,
                              task.material, cfg.rf, cfg.channel)

    args = (jax.random.split(jax.random.PRNGKey(seed), n), tasks, wrist, yaw)
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(one)).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    sec = _best(compiled, args, repeats)
    return {"readings_per_s": round(n / sec), "flops_per_reading": round(
        float(cost.get("flops", float("nan"))) / n), "compile_s": round(compile_s, 1)}


def step_case(cfg, bank, batch, steps, seed):
    env = SearchEnv(cfg)
    rng = np.random.default_rng(seed)
    tasks = bank.tasks(rng.integers(0, bank.num_scenes, batch))
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    states, _ = jax.jit(jax.vmap(env.reset))(keys, tasks)
    actions = jnp.asarray(rng.integers(0, env.num_actions, batch), jnp.int32)
    t0 = time.perf_counter()
    step = jax.jit(jax.vmap(lambda k, s, a: env.step(k, s, a, stopping_rule=False)[0])).lower(
        keys, states, actions).compile()
    compile_s = time.perf_counter() - t0
    sec = _best(step, (keys, states, actions), steps)
    return {"steps_per_s": round(batch / sec, 1), "compile_s": round(compile_s, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readings", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20, help="timed repeats of a step")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    bank = load_bank(ROOT / "data" / "eval_los_one_pile.npz")
    out = {"benchmark": "rf", "device": str(jax.devices()[0]), "models": {}}
    for model in ("gaussian", "channel"):
        cfg = load_config(ROOT / "configs" / "default.yaml", [f"rf.model={model}"])
        out["models"][model] = {
            "readings": readings_case(cfg, bank, args.readings, args.repeats, args.seed),
            "step": step_case(cfg, bank, args.batch, args.steps, args.seed)}
    rate = {m: out["models"][m]["step"]["steps_per_s"] for m in out["models"]}
    out["step_rate_ratio_channel_over_gaussian"] = round(rate["channel"] / rate["gaussian"], 3)
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        write_atomic(args.out, (text + "\n").encode())


if __name__ == "__main__":
    main()
