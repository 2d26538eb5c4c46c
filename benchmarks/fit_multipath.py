"""Fit `channel.multipath_scale`: the one global scale of the channel model's multipath (the
table's image and the scatterers, rfusion_jax/channel.py), chosen so that line-of-sight
readings have a 90th-percentile round-trip error of δ = 3.5 cm (§3 fn. 1).

    python benchmarks/fit_multipath.py [--scales 0.1,0.2,0.3,0.4] [--readings 600] [--out FILE]

Readings: tasks of the shipped LOS and NLOS banks (data/eval_los_scattered.npz,
data/eval_los_one_pile.npz, data/eval_nlos_one_pile.npz, data/eval_nlos_two_piles.npz),
antennas at a uniform wrist position in the reach box and a uniform yaw, each a reading of
`envs.search.range_with_rotation` (the gripper turns while the tag reads invalid, §4.3), as in
an episode. A reading is line of sight when neither direct path's first Fresnel zone crosses an
item (`rfusion_jax.channel.line_of_sight`); in the LOS banks most readings are not (a tag on its
item's side or far face is read through the item). The error is the valid readings' round trip
minus the true one, its median removed (a per-task tag delay b is a bias trilateration shares);
the p90 of the line-of-sight readings' is interpolated linearly over the scales to 3.5 cm. The
other readings give the NLOS bias (median) and tail (p90, p99); the same figures per bank kind
(`los_banks`, `nlos_banks`) are kept beside them. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from rf_correlation import spread  # benchmarks/: the script's own folder

from envs.scenes.banks import load_bank
from envs.search import antennas, range_with_rotation
from rfusion_jax.channel import line_of_sight
from rfusion_jax.config import load_config
from rfusion_jax.files import git_commit, write_atomic
from rfusion_jax.rf import round_trip_distance

ROOT = Path(__file__).resolve().parents[1]
LOS = ("eval_los_scattered", "eval_los_one_pile")
NLOS = ("eval_nlos_one_pile", "eval_nlos_two_piles")


@functools.lru_cache(maxsize=1)
def _reader(cfg):
    """jit(vmap) of (key, task, wrist, yaw) -> (valid, error m, line of sight) of one reading,
    compiled once per config (every bank of a scale shares it)."""
    def one(key, task, w, y):
        reading, y = range_with_rotation(key, cfg, task.tag, task.tag_axis, w, y, task.scene,
                                         task.material)
        tx, rx, _ = antennas(cfg, w, y)
        return (reading.valid, reading.round_trip - round_trip_distance(task.tag, tx, rx),
                line_of_sight(task.tag, tx, rx, task.scene, cfg.channel))
    return jax.jit(jax.vmap(one))


def errors(cfg, bank_name: str, readings: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(round-trip errors (m), line of sight (bool)) of the valid readings of `readings`
    random (task, pose) pairs."""
    bank = load_bank(ROOT / "data" / f"{bank_name}.npz")
    rng = np.random.default_rng(seed)
    tasks = bank.tasks(rng.integers(0, bank.num_scenes, readings))
    lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
    wrist = jnp.asarray(rng.uniform(lo, hi, (readings, 3)), jnp.float32)
    yaw = jnp.asarray(rng.uniform(0.0, np.pi, readings), jnp.float32)
    valid, err, clear = _reader(cfg)(jax.random.split(jax.random.PRNGKey(seed), readings),
                                     tasks, wrist, yaw)
    valid = np.asarray(valid)
    return np.asarray(err, np.float64)[valid], np.asarray(clear)[valid]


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
        read = {b: errors(cfg, b, args.readings, args.seed) for b in LOS + NLOS}
        err, clear = (np.concatenate([read[b][i] for b in LOS + NLOS]) for i in (0, 1))
        in_los_banks = np.concatenate([np.full(read[b][0].size, b in LOS) for b in LOS + NLOS])
        rows.append({"scale": scale, "los": spread(err[clear]), "nlos": spread(err[~clear]),
                     "los_banks": spread(err[in_los_banks]),
                     "nlos_banks": spread(err[~in_los_banks]),
                     "valid_fraction_los_banks": round(
                         in_los_banks.sum() / (len(LOS) * args.readings), 3)})
        print(json.dumps(rows[-1]), flush=True)
    p90 = np.array([r["los"]["p90_cm"] for r in rows]) / 100
    scales = np.array([r["scale"] for r in rows])
    order = np.argsort(p90)
    fitted = float(np.interp(args.target, p90[order], scales[order]))
    out = {"benchmark": "fit_multipath", "command": "python benchmarks/fit_multipath.py "
           + " ".join(sys.argv[1:]), "commit": git_commit(), "device": str(jax.devices()[0]),
           "target_p90_m": args.target, "rows": rows, "fitted_scale": round(fitted, 3)}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        write_atomic(args.out, (text + "\n").encode())


if __name__ == "__main__":
    main()
