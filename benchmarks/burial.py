"""How buried the NLOS targets of scene banks are: per bank, the drops settled per scene kept and,
over its scenes, the items above the target and the target's depth below the pile top.

    python benchmarks/burial.py data/eval_nlos_one_pile.npz data/eval_nlos_one_pile_buried.npz

For each target, vertical rays start at `--points` points inside it (the generator's interior
sample, `envs/scenes/visibility.py`) and are cast with MuJoCo's `mju_rayGeom` against every other
active object: "items above" counts the objects that some ray upwards meets, "depth" is the pile
surface above each point (the first hit of a ray cast down from 1 m) less the target's top, its
mean over the points (0 where the target itself is the surface). Prints one JSON object: per bank
its category, generator version, scenes, drops settled per scene kept, and the mean, median and
range of both measures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.scenes import load_bank, top_height  # noqa: E402
from envs.scenes.visibility import _interior_points  # noqa: E402

_UP, _DOWN = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
_SKY = 1.0   # rays down start this high (m), above any pile


def _ray(bank, i, j, origin, direction) -> float:
    """Distance along the ray to slot j of scene i, -1 for a miss (MuJoCo's mju_rayGeom)."""
    return mujoco.mju_rayGeom(bank.pos[i, j].astype(np.float64),
                              bank.rot[i, j].astype(np.float64).reshape(-1),
                              bank.size[i, j].astype(np.float64), origin, direction,
                              int(bank.geom_type[i, j]))


def burial(bank, i: int, points: int, rng) -> tuple[int, float]:
    """(items above, mean depth in m) of scene i's target."""
    t = int(bank.target[i])
    local = _interior_points(rng, int(bank.geom_type[i, t]), bank.size[i, t].astype(np.float64),
                             points)
    pts = bank.pos[i, t] + local @ bank.rot[i, t].T.astype(np.float64)
    others = [j for j in np.flatnonzero(bank.active[i]) if j != t]
    above = {j for j in others for p in pts if _ray(bank, i, j, p, _UP) >= 0}
    top = top_height(int(bank.geom_type[i, t]), bank.size[i, t].astype(np.float64),
                     bank.pos[i, t].astype(np.float64), bank.rot[i, t].astype(np.float64))
    depth = []
    for p in pts:
        sky = np.array([p[0], p[1], _SKY])
        hits = [d for j in np.flatnonzero(bank.active[i])
                if (d := _ray(bank, i, j, sky, _DOWN)) >= 0]
        depth.append(max(_SKY - min(hits) - top, 0.0))
    return len(above), float(np.mean(depth))


def _stats(x) -> dict:
    x = np.asarray(x, float)
    return {"mean": round(float(x.mean()), 3), "median": round(float(np.median(x)), 3),
            "min": round(float(x.min()), 3), "max": round(float(x.max()), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("banks", nargs="+", type=Path, help="evaluation banks (.npz)")
    ap.add_argument("--points", type=int, default=64, help="rays per target (default: 64)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the points (default: 0)")
    args = ap.parse_args(argv)
    out = {}
    for path in args.banks:
        bank = load_bank(path)
        rng = np.random.default_rng(args.seed)
        items, depth = zip(*(burial(bank, i, args.points, rng) for i in range(bank.num_scenes)))
        out[str(path)] = {
            "category": bank.category, "generator_version": bank.header["generator_version"],
            "scenes": bank.num_scenes,
            "drops_per_scene": round(float(bank.attempts.sum() + bank.num_scenes)
                                     / bank.num_scenes, 2),
            "items_above": _stats(items), "depth_m": _stats(depth)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
