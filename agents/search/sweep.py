"""`rfusion sweep`: seeds x a grid of settings, trained side by side, checked against the bar.

A grid key that an `HParams` field is read from (`HPARAM_KEYS`: learning rate, ζ, β, η, ε_end)
is traced: every combination of those values, times every seed, is one run of one `vmap` in one
compiled program. Any other key changes shapes or static settings: each combination of those is
a group compiled on its own, one after another. A group runs `train.init`, then `train.run` in
chunks of `chunk_size` iterations (compiled once, ahead of time; each chunk is a point of the
learning curves), the runs' axis split across the local devices where it divides evenly (else
the environments are, as in `rfusion train`); then every run's greedy policy meets the issue-5
bar (`agents.search.bar`) under the deployed stopping rule. After each group, `SWEEP_DIR` gets
`sweep.json`, `sweep.csv`, `curves.png` and `best.yaml` (`write_outputs`), written atomically;
`--resume` skips the groups that `sweep.json` holds. Entry point: `run_sweep`.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from agents.search.bar import BAR_KEY_SEED, array_medians, bar_tasks, bar_verdict
from agents.search.baselines import require_array_scan
from agents.search.dqn import HPARAM_KEYS, HParams, make_train
from agents.search.rollout import episode_keys, greedy_infos, summary
from envs.scenes import load_bank
from envs.search import SearchEnv
from rfusion_jax.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_hash,
    config_value,
    load_config,
    to_dict,
)
from rfusion_jax.files import repo_path, write_atomic

TRACED = frozenset(HPARAM_KEYS.values())
SWEEP_KIND = "rfusion-sweep"
CURVE_FIELDS = ("mean_return", "success_rate", "mean_error", "mean_travel", "loss", "epsilon")
METRICS = ("median_error_m", "p90_error_m", "median_travel_m", "median_vantage_points",
           "success_rate", "travel_ratio", "error_gap_m", "bar_met")
SPREAD = ("median_error_m", "median_travel_m", "success_rate", "travel_ratio")


def split_values(text: str) -> list[str]:
    """`text` split at the commas outside brackets: '1e-4,3e-4' -> two values, '[64,64],[32,32]'
    -> two lists."""
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += (ch in "[{") - (ch in "]}")
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    return [p.strip() for p in parts + [current]]


def with_settings(cfg: Config, settings: dict) -> Config:
    """`cfg` with the dotted keys of `settings` set to their values (validated)."""
    data = to_dict(cfg)
    for key, value in settings.items():
        *path, leaf = key.split(".")
        node = data
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = list(value) if isinstance(value, tuple) else value
    return config_from_dict(data)


def parse_grid(base: Config, specs: Sequence[str]) -> list[tuple[str, list]]:
    """Each `--grid KEY=V1,V2,...` as (key, typed values), checked against the schema: an unknown
    key, a value of the wrong type or out of range, an empty list, a repeated key or value, or
    a malformed spec raises `ValueError` (`ConfigError` for a value) naming it."""
    grid, seen = [], set()
    for spec in specs:
        key, sep, raw = spec.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--grid {spec!r}: must look like section.key=VALUE,VALUE,...")
        values = split_values(raw)
        if not any(values):
            raise ValueError(f"--grid {spec!r}: no values for {key}")
        if "" in values:
            raise ValueError(f"--grid {spec!r}: an empty value for {key}")
        if key in seen:
            raise ValueError(f"--grid {spec!r}: {key} is already swept by another --grid")
        if key == "train.seed":
            raise ValueError(f"--grid {spec!r}: seeds are swept by --seeds, not train.seed")
        seen.add(key)
        typed = []
        for value in values:
            try:
                cfg = config_from_dict(to_dict(base), [f"{key}={value}"])
            except ConfigError as e:
                raise e.at(f"--grid {spec}") from None
            typed.append(config_value(cfg, key))
        if len(set(typed)) < len(typed):
            raise ValueError(f"--grid {spec!r}: {key} repeats a value")
        grid.append((key, typed))
    return grid


def combinations(grid: list[tuple[str, list]], traced: bool) -> list[dict]:
    """Every combination of the traced (or of the static) keys' values, as {key: value}."""
    part = [(k, v) for k, v in grid if (k in TRACED) == traced]
    return [dict(zip([k for k, _ in part], values))
            for values in itertools.product(*(v for _, v in part))]


def label(settings: dict) -> str:
    """'key=value, ...' of `settings`; 'base' when there are none."""
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in settings.items()) or "base"


def plan(base: Config, grid: list[tuple[str, list]]) -> list[tuple[dict, list[dict]]]:
    """The compiled groups, each (static settings, the traced settings of its combinations),
    every combination's config built once here so that a bad one (or an environment the array
    scan of the bar cannot run in) is refused before any compile, naming it."""
    groups, traced = [], combinations(grid, traced=True)
    for static in combinations(grid, traced=False):
        for settings in traced:
            try:
                with_settings(base, {**static, **settings})
            except ConfigError as e:
                raise e.at(f"--grid combination {label({**static, **settings})}") from None
        require_array_scan(with_settings(base, static))
        groups.append((static, traced))
    return groups


def chunk_size(iterations: int, log_interval: int) -> int:
    """The largest divisor of `iterations` not above `log_interval`: every chunk the same
    length, so one compiled program runs them all."""
    return max(d for d in range(1, min(iterations, log_interval) + 1) if iterations % d == 0)


def run_sharding(n_runs: int) -> jax.sharding.NamedSharding | None:
    """The runs' axis split across the local devices, or None on one device or when they do
    not divide `n_runs` (then `make_train` splits the environments)."""
    devices = jax.local_devices()
    if len(devices) == 1 or n_runs % len(devices):
        return None
    mesh = jax.sharding.Mesh(np.array(devices), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def evaluate_runs(env: SearchEnv, network, params, tasks, key: jax.Array) -> dict:
    """Every run's greedy policy on `tasks`, one run at a time in one compiled program.

    Args:
      env, network: the environment and the Q-network of the runs.
      params: the network's parameters stacked over runs (leading axis).
      tasks, key: the episodes (leading axis) and the key of their `episode_keys(key, n)`.
    Returns:
      per-episode `env.info` as numpy arrays of shape (runs, episodes, ...).
    """
    keys = episode_keys(key, jax.tree.leaves(tasks)[0].shape[0])
    return jax.tree.map(np.asarray, jax.jit(lambda ps: jax.lax.map(
        lambda p: greedy_infos(env, network, p, keys, tasks), ps))(params))


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run_group(cfg: Config, traced: list[dict], seeds: int, tasks, eval_tasks,
              progress: Callable[[dict], None]) -> dict:
    """Trains the runs of one compiled group under one vmap and checks each against the bar.

    Args:
      cfg: the group's config (base config plus its static settings).
      traced: the traced settings of each combination; each runs with `seeds` seeds.
      tasks, eval_tasks: the training episodes and the bar's episodes (`bar_tasks`).
      progress: called with {'phase', 'iteration'[, 'env_steps_per_s']} as it goes.
    Returns:
      its runs (settings, seed, curve, `METRICS`), the array scan's medians and timings
      (`compile_s`: `init` compiled and run, and the chunk compiled).
    """
    t = cfg.train
    runs = [(s, seed) for s in traced for seed in range(seeds)]
    sharding = run_sharding(len(runs))
    train = make_train(cfg, tasks, shard_envs=sharding is None)
    hps = jax.tree.map(lambda *x: jnp.stack(x), *(
        HParams.from_config(with_settings(cfg, s)) for s, _ in runs))
    keys = jnp.stack([jax.random.PRNGKey(t.seed + seed) for _, seed in runs])
    # every input and output leaf has the runs' axis first: one sharding for all of them
    placed = {} if sharding is None else {"in_shardings": sharding, "out_shardings": sharding}
    chunk = chunk_size(t.iterations, t.log_interval)
    progress({"phase": "compiling", "iteration": 0})
    start = time.perf_counter()
    carry = jax.jit(jax.vmap(train.init), **placed)(keys, hps)
    run = jax.jit(jax.vmap(lambda c: train.run(c, chunk)), **placed).lower(carry).compile()
    compile_s = time.perf_counter() - start
    curves = [[] for _ in runs]
    for it in range(chunk, t.iterations + 1, chunk):
        t0 = time.perf_counter()
        carry, m = jax.block_until_ready(run(carry))
        rate = len(runs) * t.num_envs * chunk / (time.perf_counter() - t0)
        m = jax.device_get(m)
        for r, curve in enumerate(curves):
            curve.append({"iteration": it, **{k: _finite(float(m[k][r])) for k in CURVE_FIELDS}})
        progress({"phase": "training", "iteration": it, "env_steps_per_s": rate})
    train_s = time.perf_counter() - start - compile_s
    progress({"phase": "evaluating", "iteration": t.iterations})
    env, k_eval = SearchEnv(cfg), jax.random.PRNGKey(BAR_KEY_SEED)
    array = array_medians(env, eval_tasks)[0]  # the bar's draw, BAR_KEY_SEED
    info = evaluate_runs(env, train.network, carry.params, eval_tasks, k_eval)
    results = []
    for r, (settings, seed) in enumerate(runs):
        s = summary(jax.tree.map(lambda x, r=r: x[r], info))
        metrics = {**s, **bar_verdict(s["median_error_m"], s["median_travel_m"], array)}
        results.append({"settings": settings, "seed": t.seed + seed,
                        "metrics": {k: metrics[k] for k in METRICS}, "curve": curves[r]})
    return {"config_hash": config_hash(cfg), "chunk": chunk, "compile_s": compile_s,
            "train_s": train_s, "eval_s": time.perf_counter() - start - compile_s - train_s,
            "array": {"median_error_m": array[0], "median_travel_m": array[1]},
            "devices": len(jax.local_devices()), "run_axis_sharded": sharding is not None,
            "runs": results}


def all_runs(doc: dict) -> list[dict]:
    """Every finished run, its settings the group's static ones plus its own."""
    return [{**r, "group": g, "settings": {**group["static"], **r["settings"]}}
            for g, group in doc["groups"].items() for r in group["runs"]]


def spread(doc: dict) -> list[dict]:
    """Each combination's spread across its seeds: median, min and max of the `SPREAD` metrics
    and how many seeds met the bar."""
    combos: dict[str, list[dict]] = {}
    for r in all_runs(doc):
        combos.setdefault(label(r["settings"]), []).append(r)
    rows = []
    for name, runs in combos.items():
        row = {"settings": runs[0]["settings"], "label": name, "seeds": len(runs),
               "seeds_meeting_bar": sum(r["metrics"]["bar_met"] for r in runs)}
        for k in SPREAD:
            x = [r["metrics"][k] for r in runs]
            row[k] = {"median": float(np.median(x)), "min": min(x), "max": max(x)}
        rows.append(row)
    return rows


def best(rows: list[dict]) -> dict:
    """The combination with the most seeds meeting the bar, then the highest median success
    rate, then the lowest median error."""
    return max(rows, key=lambda r: (r["seeds_meeting_bar"], r["success_rate"]["median"],
                                    -r["median_error_m"]["median"]))


def csv_text(doc: dict) -> str:
    """One row per run: group, each grid key, seed, the `METRICS`."""
    keys = [k for k, _ in doc["spec"]["grid"]]
    buf = io.StringIO()
    out = csv.writer(buf, lineterminator="\n")
    out.writerow(["group", *keys, "seed", *METRICS])
    for r in all_runs(doc):
        out.writerow([r["group"], *(json.dumps(r["settings"][k]) for k in keys), r["seed"],
                      *(r["metrics"][k] for k in METRICS)])
    return buf.getvalue()


def curves_png(doc: dict) -> bytes:
    """Training mean return and mean error per chunk against iterations: each combination's
    median across seeds, its min-max band shaded."""
    from envs.viewer import pyplot
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    combos: dict[str, list[list[dict]]] = {}
    for r in all_runs(doc):
        combos.setdefault(label(r["settings"]), []).append(r["curve"])
    for name, curves in combos.items():
        x = [p["iteration"] for p in curves[0]]
        for ax, field in zip(axes, ("mean_return", "mean_error")):
            y = np.array([[np.nan if p[field] is None else p[field] for p in c] for c in curves])
            line, = ax.plot(x, np.nanmedian(y, axis=0), label=f"{name} ({len(curves)} seeds)")
            ax.fill_between(x, np.nanmin(y, axis=0), np.nanmax(y, axis=0), alpha=0.2,
                            color=line.get_color())
    for ax, title in zip(axes, ("training episodes' mean return", "training mean error (m)")):
        ax.set(xlabel="iteration", title=title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def best_yaml(base: Config, top: dict, out: Path) -> Path:
    """The best combination's whole config as `out`, checked to load back as the same config."""
    cfg = with_settings(base, top["settings"])
    text = (f"# rfusion sweep: the best of its combinations ({top['label']}), "
            f"{top['seeds_meeting_bar']}/{top['seeds']} seeds meeting the issue-5 bar\n"
            + yaml.safe_dump(to_dict(cfg), sort_keys=False))
    write_atomic(out, text.encode())
    if config_hash(load_config(out)) != config_hash(cfg):
        raise RuntimeError(f"{out}: does not load back as the config it was written from")
    return out


def write_outputs(out: Path, doc: dict) -> None:
    """From the finished groups: sweep.json (the spec, every run's settings, seed, curve and
    metrics, each combination's `spread`, the `best`), sweep.csv (`csv_text`), curves.png
    (`curves_png`) and best.yaml (`best_yaml`, for `rfusion train --config`)."""
    rows = spread(doc)
    top = best(rows)
    doc = {**doc, "combinations": rows, "best": top}
    best_yaml(config_from_dict(doc["spec"]["config"]), top, out / "best.yaml")
    write_atomic(out / "sweep.csv", csv_text(doc).encode())
    write_atomic(out / "curves.png", curves_png(doc))
    write_atomic(out / "sweep.json", (json.dumps(doc, indent=1) + "\n").encode())


def start(out: Path, spec: dict, resume: bool) -> dict:
    """The sweep document: a new one, or with `resume` the one in `out`, whose spec must match."""
    path = out / "sweep.json"
    if not resume:
        if path.exists():
            raise FileExistsError(f"{out} already holds a sweep; pass --resume to continue it "
                                  f"or choose another --out")
        return {"kind": SWEEP_KIND, "spec": spec, "groups": {}}
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot resume from it ({e})") from None
    if doc.get("kind") != SWEEP_KIND:
        raise ValueError(f"{path}: field 'kind' is {doc.get('kind')!r}, expected {SWEEP_KIND!r}")
    for field, value in spec.items():
        if doc["spec"].get(field) != value:
            raise ValueError(f"{path}: its sweep's '{field}' differs from this command's; "
                             f"resume with the same --config, --set, --grid, --seeds and "
                             f"--eval-episodes, or choose another --out")
    return doc


def run_sweep(base: Config, grid_specs: Sequence[str], seeds: int, out: Path,
              resume: bool = False, eval_episodes: int | None = None,
              progress: Callable[[dict], None] = lambda _: None) -> dict:
    """Runs (or resumes) a sweep into `out`.

    Args:
      base: the config every setting of the grid overrides.
      grid_specs: the `--grid KEY=V1,V2,...` strings (`parse_grid`).
      seeds: runs per combination, seeds `train.seed` + 0 .. seeds - 1.
      out: the sweep directory; with `resume`, one this same sweep wrote.
      eval_episodes: evaluate on the first that many episodes of each bank (None: all).
      progress: called per event with group, groups, label, runs, runs_done, runs_total,
        phase ('compiling', 'training', 'evaluating', 'done'), iteration, iterations and,
        while training, env_steps_per_s.
    Returns:
      the sweep document, as written to `out/sweep.json`.
    """
    if seeds < 1:
        raise ValueError(f"--seeds {seeds}: must be at least 1")
    if eval_episodes is not None and eval_episodes < 1:
        raise ValueError(f"--eval-episodes {eval_episodes}: must be at least 1")
    grid = parse_grid(base, grid_specs)
    groups = plan(base, grid)
    spec = json.loads(json.dumps({"config": to_dict(base), "grid": grid, "seeds": seeds,
                                  "eval_episodes": eval_episodes}))
    out = Path(out)
    doc = start(out, spec, resume)
    todo = [(i, g) for i, g in enumerate(groups) if label(g[0]) not in doc["groups"]]
    per_group = [len(traced) * seeds for _, traced in groups]
    done = sum(per_group) - sum(per_group[i] for i, _ in todo)
    if todo:
        bank = load_bank(repo_path(base.train.bank), expect_category="train")
        tasks, evaluation = bank.tasks(*bank.episodes()), bar_tasks(eval_episodes)
    for i, (static, traced) in todo:
        cfg = with_settings(base, static)
        info = {"group": i + 1, "groups": len(groups), "label": label(static),
                "runs": per_group[i], "runs_done": done, "runs_total": sum(per_group),
                "iterations": cfg.train.iterations}
        result = run_group(cfg, traced, seeds, tasks, evaluation,
                           lambda event, info=info: progress({**info, **event}))
        doc["groups"][label(static)] = json.loads(json.dumps({"static": static, **result}))
        done += per_group[i]
        write_outputs(out, doc)
        progress({**info, "runs_done": done, "phase": "done",
                  "iteration": cfg.train.iterations})
    return json.loads((out / "sweep.json").read_text())
