"""Fit `channel.multipath_scale`: the one global scale of the channel model's multipath (the
table's image and the scatterers, rfusion_jax/channel.py), chosen so that line-of-sight
readings have a 90th-percentile round-trip error of δ = 3.5 cm (§3 fn. 1).

    python benchmarks/fit_multipath.py [--scales 0.1,0.2,0.3,0.4] [--readings 600] [--out FILE]

Readings: tasks of the shipped line-of-sight banks (data/eval_los_scattered.npz and
data/eval_los_one_pile.npz), antennas at a uniform wrist position in the reach box and a
uniform yaw, each a reading of `envs.search.range_with_rotation` (the gripper turns while the
tag reads invalid, §4.3), as in an episode. The error is the valid readings' round trip minus
the true one, its median removed (a per-task tag delay b is a bias trilateration shares); the
p90 of its magnitude is interpolated linearly over the scales to 3.5 cm. The same readings
give, for the NLOS banks, the bias (median) and the tail (p90, p99). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from rf_correlation import spread  # benchmarks/: the script's own folder

from envs.scenes.banks import load_bank
from envs.search import antennas, range_with_rotation
from rfusion_jax.config import load_config
from rfusion_jax.files import write_atomic
from rfusion_jax.rf import round_trip_distance

ROOT = Path(__file__).resolve().parents[1]
LOS = ("eval_los_scattered", "eval_los_one_pile")
NLOS = ("eval_nlos_one_pile", "eval_nlos_two_piles")


def errors(cfg, bank_name: str, readings: int, seed: int) -> np.ndarray:
    """Round-trip errors (m) of the valid readings of `readings` random (task, pose) pairs."""
    bank = load_bank(ROOT / "data" / f"{bank_name}.npz")
    rng = np.random.default_rng(seed)
    tasks = bank.tasks(rng.integers(0, bank.num_scenes, readings))
    lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
    wrist = jnp.asarray(rng.uniform(lo, hi, (readings, 3)), jnp.float32)
    yaw = jnp.asarray(rng.uniform(0.0, np.pi, readings), jnp.float32)

    def one(key, task, w, y):
        reading, y = range_with_rotation(key, cfg, task.tag, task.tag_axis, w, y, task.scene,
                                         task.material)
        tx, rx, _ = antennas(cfg, w, y)
        return reading.valid, reading.round_trip - round_trip_distance(task.tag, tx, rx)

    valid, err = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), readings),
                                        tasks, wrist, yaw)
    return np.asarray(err, np.float64)[np.asarray(valid)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="0.1,0.2,0.3,0.4")
    ap.add_argument("--readings", type=int, default=600, help="per bank and scale")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", type=float, default=0.035, help="LOS p90 to fit (m), fn. 1")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    for scale in (float(s) for s in args.scales.split(",")):
        cfg = load_config(ROOT / "configs" / "default.yaml",
                          ["rf.model=channel", f"channel.multipath_scale={scale}"])
        los = np.concatenate([errors(cfg, b, args.readings, args.seed) for b in LOS])
        nlos = np.concatenate([errors(cfg, b, args.readings, args.seed) for b in NLOS])
        rows.append({"scale": scale, "los": spread(los), "nlos": spread(nlos),
                     "valid_fraction_los": round(los.size / (len(LOS) * args.readings), 3)})
        print(json.dumps(rows[-1]), flush=True)
    p90 = np.array([r["los"]["p90_cm"] for r in rows]) / 100
    scales = np.array([r["scale"] for r in rows])
    order = np.argsort(p90)
    fitted = float(np.interp(args.target, p90[order], scales[order]))
    out = {"benchmark": "fit_multipath", "target_p90_m": args.target, "rows": rows,
           "fitted_scale": round(fitted, 3)}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        write_atomic(args.out, (text + "\n").encode())


if __name__ == "__main__":
    main()
