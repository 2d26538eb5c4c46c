"""Spatial correlation of the channel model's round-trip errors (issue 17, acceptance test 4):
the same pose read twice, and poses displaced by 0-60 cm, per scene category.

    python benchmarks/rf_correlation.py [--scenes 50] [--poses 80] [--seed 0]
        [--displacements 0,1,2,5,10,20,40,60] [--out FILE.json] [--png FILE.png]

Readings: for each shipped evaluation bank of the five categories (data/eval_*.npz, two LOS and
three NLOS), the designated target of each of its first `--scenes` scenes, `--poses` wrist
poses each, uniform in the reach box with a yaw uniform in [0, π); each a reading under
`rf.model: channel` (`rfusion_jax.channel.sample_reading` at the antennas of
`envs.search.antennas`, no turn of the gripper, so that both readings of a pair share the
yaw), its error the round trip minus the true one. Each pose is read again displaced
horizontally by d in a uniformly drawn direction (yaw kept; d = 0: the same pose with a fresh
key), every d with keys of its own. Per d and category: Spearman ρ between the paired errors
over the pairs valid both times (`scipy.stats.spearmanr`), with a 95% interval (Fisher z with
σ = √(1.06 / (n − 3)), Fieller, Hartley and Pearson 1957), and ρ of the errors with each
scene's mean removed (what the per-task tag delay b and a pile's bias, shared by every pose of
a scene, leave out). The first readings give each category's bias (median error) and the
p90 / p99 of |error − median|, and pooled over the line-of-sight readings (neither direct
path's first Fresnel zone crosses an item, `rfusion_jax.channel.line_of_sight`, whatever the
bank) and the others the issue's numbers: LOS p90 (median removed, 3.0-4.0 cm), NLOS bias
(positive) and tails; `los_banks` and `nlos_banks` pool by bank instead. Prints and writes one JSON
object; `--png` draws ρ against d and the error distributions (matplotlib, Agg).
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.scenes.banks import load_bank
from envs.search import antennas
from rfusion_jax.channel import line_of_sight, round_trip_error, sample_reading
from rfusion_jax.config import load_config
from rfusion_jax.files import git_commit, repo_relative, write_atomic

ROOT = Path(__file__).resolve().parents[1]
LOS = ("los_scattered", "los_one_pile")
NLOS = ("nlos_one_pile", "nlos_two_piles", "nlos_big_small_pile")
OVERRIDES = ["rf.model=channel"]


@functools.lru_cache(maxsize=2)
def _reader(cfg):
    """jit(vmap) of (key, task, wrist, yaw) -> (valid, error m, line of sight) of one
    channel-model reading."""
    def one(key, task, wrist, yaw):
        tx, rx, axis = antennas(cfg, wrist, yaw)
        reading = sample_reading(key, task.tag, tx, rx, task.tag_axis, axis, task.scene,
                                 task.material, cfg.rf, cfg.channel)
        return (reading.valid, round_trip_error(reading, task.tag, tx, rx),
                line_of_sight(task.tag, tx, rx, task.scene, cfg.channel))
    return jax.jit(jax.vmap(one))


def _spearman(a: np.ndarray, b: np.ndarray) -> tuple[float, list[float]]:
    """Spearman ρ and its 95% interval (Fisher z, σ = √(1.06 / (n − 3)))."""
    from scipy.stats import spearmanr
    if a.size < 4:
        return float("nan"), [float("nan")] * 2
    rho = float(spearmanr(a, b)[0])
    z, half = np.arctanh(np.clip(rho, -0.999999, 0.999999)), 1.96 * np.sqrt(1.06 / (a.size - 3))
    return rho, [float(np.tanh(z - half)), float(np.tanh(z + half))]


def _centred(err: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """`err` less the mean of its own scene's entries."""
    means = np.zeros(scene.max() + 1)
    np.add.at(means, scene, err)
    return err - (means / np.maximum(np.bincount(scene, minlength=means.size), 1))[scene]


def spread(err: np.ndarray) -> dict:
    """Bias (median) and p90 / p99 of |error − median|, cm."""
    med = float(np.median(err))
    dev = np.abs(err - med)
    return {"readings": int(err.size), "median_cm": round(100 * med, 2),
            "p90_cm": round(100 * float(np.percentile(dev, 90)), 2),
            "p99_cm": round(100 * float(np.percentile(dev, 99)), 2)}


def category_case(cfg, bank, scenes: int, poses: int, displacements: list[float], seed: int):
    """(summary dict, first errors of the valid readings) of one bank (module docstring)."""
    rng = np.random.default_rng(seed)
    scene = np.repeat(np.arange(min(scenes, bank.num_scenes)), poses)
    n = scene.size
    tasks = bank.tasks(scene)
    lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
    wrist = rng.uniform(lo, hi, (n, 3))
    yaw = jnp.asarray(rng.uniform(0.0, np.pi, n), jnp.float32)
    turn = rng.uniform(0.0, 2 * np.pi, n)
    direction = np.stack([np.cos(turn), np.sin(turn), np.zeros(n)], axis=1)
    read = _reader(cfg)
    key = jax.random.PRNGKey(seed)

    def at(i, d):
        v, e, clear = read(jax.random.split(jax.random.fold_in(key, i), n), tasks,
                           jnp.asarray(wrist + d * direction, jnp.float32), yaw)
        return np.asarray(v), np.asarray(e, np.float64), np.asarray(clear)

    v0, e0, clear0 = at(0, 0.0)
    rows = []
    for i, d in enumerate(displacements):
        v, e, _ = at(i + 1, d)
        ok = v0 & v
        rho, ci = _spearman(e0[ok], e[ok])
        centred, _ = _spearman(_centred(e0[ok], scene[ok]), _centred(e[ok], scene[ok]))
        rows.append({"d_cm": round(100 * d, 1), "pairs": int(ok.sum()), "rho": round(rho, 4),
                     "ci95": [round(x, 4) for x in ci],
                     "rho_scene_centred": round(centred, 4)})
    out = {"scenes": int(scene.max() + 1), "poses_per_scene": poses,
           "valid_fraction": round(float(v0.mean()), 3), "errors": spread(e0[v0]),
           "line_of_sight_fraction": round(float(clear0[v0].mean()), 3),
           "correlation": rows}
    return out, e0[v0], clear0[v0]


def plot(result: dict, errors: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for j, (name, case) in enumerate(result["categories"].items()):
        colour = f"C{j}"
        rows = case["correlation"]
        d = [r["d_cm"] for r in rows]
        ax.plot(d, [r["rho"] for r in rows], "o-", color=colour, label=name)
        ax.fill_between(d, [r["ci95"][0] for r in rows], [r["ci95"][1] for r in rows],
                        color=colour, alpha=0.15, lw=0)
        ax.plot(d, [r["rho_scene_centred"] for r in rows], "--", color=colour, lw=1)
        err = np.sort(100 * errors[name])
        bx.plot(err, np.arange(1, err.size + 1) / err.size, color=colour,
                ls="-" if name in LOS else "--", label=name)
    ax.axhline(0.98, color="grey", lw=0.8, ls=":")
    ax.set_xscale("function", functions=(lambda x: np.sqrt(np.maximum(x, 0.0)), np.square))
    ticks = sorted({r["d_cm"] for c in result["categories"].values() for r in c["correlation"]})
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.set_xlim(0.0, 1.05 * max(ticks))
    ax.set_xlabel("antenna displacement d (cm, √ scale; 0: same pose, fresh key)")
    ax.set_ylabel("Spearman ρ of the paired round-trip errors")
    ax.set_title("solid: errors; dashed: each scene's mean removed", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    bx.set_xlabel("round-trip error (cm)")
    bx.set_ylabel("fraction of valid readings")
    pooled = result["pooled"]
    bx.set_title(f"LOS p90 (median removed) {pooled['los']['p90_cm']:.2f} cm; NLOS bias "
                 f"{pooled['nlos']['median_cm']:+.2f} cm", fontsize=9)
    bx.set_xlim(-10, 30)
    bx.grid(alpha=0.3)
    bx.legend(fontsize=8)
    fig.suptitle(f"channel model (rf.model: channel): {result['commit'][:7]}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=50, help="scenes per bank (default: all 50)")
    ap.add_argument("--poses", type=int, default=80, help="wrist poses per scene")
    ap.add_argument("--displacements", default="0,1,2,5,10,20,40,60", help="cm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.poses < 1:
        raise SystemExit(f"--scenes {args.scenes} and --poses {args.poses} must be at least 1")
    displacements = [float(x) / 100 for x in args.displacements.split(",")]
    t0 = time.perf_counter()
    cfg = load_config(ROOT / "configs" / "default.yaml", OVERRIDES)
    command = (f"python benchmarks/rf_correlation.py --scenes {args.scenes} --poses {args.poses}"
               f" --displacements {args.displacements} --seed {args.seed}"
               + (f" --out {repo_relative(args.out)}" if args.out else "")
               + (f" --png {repo_relative(args.png)}" if args.png else ""))
    result = {"benchmark": "rf_correlation", "device": str(jax.devices()[0]),
              "command": command, "commit": git_commit(), "config": "configs/default.yaml",
              "overrides": OVERRIDES, "banks": {}, "categories": {}}
    errors, clear = {}, {}
    for name in LOS + NLOS:
        path = ROOT / "data" / f"eval_{name}.npz"
        result["banks"][name] = repo_relative(path)
        case, errors[name], clear[name] = category_case(cfg, load_bank(path), args.scenes,
                                                        args.poses, displacements, args.seed)
        result["categories"][name] = case
        print(json.dumps({name: case}), flush=True)
    err, sight = (np.concatenate([d[n] for n in LOS + NLOS]) for d in (errors, clear))
    result["pooled"] = {"los": spread(err[sight]), "nlos": spread(err[~sight]),
                        "los_banks": spread(np.concatenate([errors[n] for n in LOS])),
                        "nlos_banks": spread(np.concatenate([errors[n] for n in NLOS]))}
    same = [c["correlation"][0] for c in result["categories"].values()
            if c["correlation"][0]["d_cm"] == 0]
    result["checks"] = {
        "same_pose_rho_min": min(r["rho"] for r in same) if same else None,
        "rho_falls_0_to_max_d": all(c["correlation"][-1]["rho"] < c["correlation"][0]["rho"]
                                    for c in result["categories"].values()),
        "los_p90_in_3_to_4_cm": 3.0 <= result["pooled"]["los"]["p90_cm"] <= 4.0,
        "nlos_bias_positive": result["pooled"]["nlos"]["median_cm"] > 0,
        "nlos_p99_over_los_p99": round(result["pooled"]["nlos"]["p99_cm"]
                                       / result["pooled"]["los"]["p99_cm"], 2)}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        write_atomic(args.out, (text + "\n").encode())
    if args.png:
        plot(result, errors, args.png)
        print(f"wrote {args.png}")
    return result


if __name__ == "__main__":
    main()
