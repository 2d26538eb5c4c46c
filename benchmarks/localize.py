"""Trilateration benchmark: throughput batched over problems, and accuracy against scipy.

    python benchmarks/localize.py [--problems 4096] [--scipy-problems 1024] [--out FILE]

Each problem: a tag uniform in the paper's workspace (0.7 x 1 x 0.3 m, §7) with a dipole at a
random yaw tilted up to 30°, N wrist vantage points uniform in the reach box at random yaws,
and readings from `sample_range` under the paper's noise model (σ with 90% within δ = 3.5 cm,
multipath outliers, SNR validity). Both solvers start at the workspace centre and are kept in the
workspace box. scipy runs `least_squares(loss=<same robust loss>, f_scale=<same scale>)` in
float64 on the first `--scipy-problems` problems. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from envs.search import antennas
from rfusion_jax.config import load_config
from rfusion_jax.localize import trilaterate
from rfusion_jax.rf import sample_range

ROOT = Path(__file__).resolve().parents[1]


def sample_problem(key, cfg):
    """A tag uniform in the workspace with a dipole at a random yaw, tilted up to 30° from the
    table (tags on items lying on it), and its unit axis."""
    k_tag, k_axis = jax.random.split(key)
    tag = jax.random.uniform(k_tag, (3,), minval=jnp.asarray(cfg.workspace.lower),
                             maxval=jnp.asarray(cfg.workspace.upper))
    yaw, tilt = jax.random.uniform(k_axis, (2,), minval=jnp.array([0.0, -jnp.pi / 6]),
                                   maxval=jnp.array([jnp.pi, jnp.pi / 6]))
    axis = jnp.array([jnp.cos(yaw) * jnp.cos(tilt), jnp.sin(yaw) * jnp.cos(tilt), jnp.sin(tilt)])
    return tag, axis


def make_problems(key, cfg, n_problems: int, n_vantage: int):
    """Stacked (tag, tx, rx, round_trip, valid) for `n_problems` random problems."""
    def one(k):
        k_prob, k_wrist, k_yaw, k_read = jax.random.split(k, 4)
        tag, axis = sample_problem(k_prob, cfg)
        wrists = jax.random.uniform(k_wrist, (n_vantage, 3),
                                    minval=jnp.asarray(cfg.workspace.reach_lower),
                                    maxval=jnp.asarray(cfg.workspace.reach_upper))
        yaws = jax.random.uniform(k_yaw, (n_vantage,), maxval=jnp.pi)
        tx, rx, pol = jax.vmap(lambda w, y: antennas(cfg, w, y))(wrists, yaws)
        readings = jax.vmap(lambda kk, t, r, a: sample_range(kk, tag, t, r, axis, a, cfg.rf))(
            jax.random.split(k_read, n_vantage), tx, rx, pol)
        return tag, tx, rx, readings.round_trip, readings.valid
    return jax.jit(jax.vmap(one))(jax.random.split(key, n_problems))


def error_stats(err: np.ndarray) -> dict:
    """Median and 90th percentile, per axis (|Δx|, |Δy|, |Δz|) and in norm, in metres."""
    norm = np.linalg.norm(err, axis=-1)
    return {"median_m": float(np.median(norm)), "p90_m": float(np.percentile(norm, 90)),
            "median_xyz_m": np.median(np.abs(err), axis=0).round(5).tolist(),
            "p90_xyz_m": np.percentile(np.abs(err), 90, axis=0).round(5).tolist()}


def scipy_solve(tx, rx, d, valid, init, lower, upper, params) -> np.ndarray:
    """float64 reference: scipy's trust-region reflective robust least squares in the box."""
    tx, rx, d = tx[valid], rx[valid], d[valid]
    if len(d) < 3:
        return init
    def fun(p):
        return np.linalg.norm(p - tx, axis=1) + np.linalg.norm(p - rx, axis=1) - d
    def jac(p):
        return ((p - tx) / np.linalg.norm(p - tx, axis=1, keepdims=True)
                + (p - rx) / np.linalg.norm(p - rx, axis=1, keepdims=True))
    res = least_squares(fun, init, jac=jac, bounds=(lower, upper), loss=params.loss,
                        f_scale=params.loss_scale, method="trf")
    return res.x


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--problems", type=int, default=4096)
    ap.add_argument("--scipy-problems", type=int, default=1024)
    ap.add_argument("--vantage", type=int, nargs="+", default=[3, 5, 9, 13])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)
    lower = np.asarray(cfg.workspace.lower, np.float32)
    upper = np.asarray(cfg.workspace.upper, np.float32)
    init = 0.5 * (lower + upper)
    solve = jax.jit(jax.vmap(lambda t, r, d, v: trilaterate(
        t, r, d, v, jnp.asarray(init), cfg.localize, bounds=(jnp.asarray(lower),
                                                              jnp.asarray(upper)))))
    out = {"benchmark": "localize", "backend": jax.default_backend(),
           "device": str(jax.devices()[0]), "problems": args.problems,
           "scipy_problems": args.scipy_problems, "loss": cfg.localize.loss,
           "iterations": cfg.localize.iterations, "max_outliers": cfg.localize.max_outliers,
           "sigma_round_trip_m": cfg.rf.sigma, "outlier_rate": cfg.rf.outlier_rate,
           "by_vantage_points": {}}
    key = jax.random.PRNGKey(args.seed)
    for n in args.vantage:
        key, k = jax.random.split(key)
        tag, tx, rx, d, valid = make_problems(k, cfg, args.problems, n)
        t0 = time.perf_counter()
        est = jax.block_until_ready(solve(tx, rx, d, valid))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(solve(tx, rx, d, valid))
            times.append(time.perf_counter() - t0)
        ours_s = float(np.median(times))
        m = args.scipy_problems
        np_args = [np.asarray(a, np.float64) for a in (tx, rx, d)]
        v_np = np.asarray(valid)
        t0 = time.perf_counter()
        ref = np.stack([scipy_solve(np_args[0][i], np_args[1][i], np_args[2][i], v_np[i],
                                    init.astype(np.float64), lower, upper, cfg.localize)
                        for i in range(m)])
        scipy_s = time.perf_counter() - t0
        tag_np, pos = np.asarray(tag), np.asarray(est.position)
        ours_rate = args.problems / ours_s
        scipy_rate = m / scipy_s
        out["by_vantage_points"][str(n)] = {
            "valid_readings_mean": float(v_np.sum(-1).mean()),
            "ok_fraction": float(np.asarray(est.ok).mean()),
            "ours": {**error_stats(pos - tag_np), "per_second": ours_rate,
                     "compile_s": round(compile_s, 2)},
            "ours_on_scipy_subset": error_stats(pos[:m] - tag_np[:m]),
            "scipy": {**error_stats(ref - tag_np[:m]), "per_second": scipy_rate},
            "speed_ratio_ours_over_scipy": ours_rate / scipy_rate,
            "median_gap_to_scipy_m": float(np.median(np.linalg.norm(pos[:m] - ref, axis=-1))),
        }
    text = json.dumps(out, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return out


if __name__ == "__main__":
    main()
