"""Why retrieval episodes fail: per scene, RFusion (§5) and the vision-only baseline (§9.3),
with every failed episode's mode, as JSON.

    python benchmarks/retrieval_failures.py --bank data/eval_nlos_one_pile_buried.npz ... \
        [--scenes N] [--seed 0] --out runs/diag    # one CATEGORY.json per bank

The episodes are the ones `rfusion eval --retrieval` runs for a bank given alone (bank index 0:
episode i has key fold_in(fold_in(key(seed), 0), i), `bank_episode_keys`), with the shipped
policy and GG-CNN and configs/default.yaml's grasp and retrieval sections. Per episode: success,
picks, attempts, aborted, target_lost, the first localization's error and the final estimate's
error (m), localization rounds, whether the target was ever held, whether a held target failed
verification, the grasp events (held slot, verified, centre, width, valid) and a failure mode:

  held_not_verified  the target was lifted but not verified (set aside)
  lost_off_table     the target left the workspace in a re-settle
  aborted_far        max_empty_grasps empty grasps in a row, the estimate > 5 cm off the tag
  aborted:WHY        the same with the estimate within 5 cm; WHY is the commonest reason of its
                     empty grasps (`empty_reason`): invalid (the planner returned none), blocked
                     (the top-most item over the closing line does not reach down to the closing
                     height: the fingers stop on it), no_fit (an open fingertip lands inside
                     it), nothing (no item over the line)
  max_picks_far      the pick cap reached, estimate > 5 cm off
  max_picks          the pick cap reached, estimate within 5 cm
  other              anything else

Per scene also `uncover_picks` (`uncover_picks`, also listed alone: `--methods ""` computes
only it, without localizing): 1 + the items resting on the target directly
or transitively in the bank's settled scene (MuJoCo contacts within `CONTACT_GAP`, the normal
within 60° of vertical, `resting_on`): the picks of a method that lifts each of them off before
the target. It bounds the picks from below only as far as every such item must be picked, which
the simulation does not enforce: an item resting on one that is lifted out may slide off in the
re-settle, the vision-only baseline grasps the target once most of it shows, and RFusion's
closing line can miss an item lying on part of the target. The summary counts the scenes each
method solved in fewer picks. Its median per category says whether "RFusion needs at most half
the vision-only baseline's median picks" (issue 21, §9.3) can be met by uncovering at all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agents.evaluation.retrieval import GRASPING, grasp_planner, policy_localizer  # noqa: E402
from agents.grasping.ggcnn import load_ggcnn  # noqa: E402
from agents.grasping.planner import grasp_intrinsics  # noqa: E402
from agents.search.dqn import greedy_policy, load_policy  # noqa: E402
from agents.search.rollout import bank_episode_keys  # noqa: E402
from envs.retrieval import (  # noqa: E402
    NO_ITEM,
    RetrievalEnv,
    closing_line,
    episode_metrics,
    run_mechanical_search,
    run_retrieval,
    vertical_extent,
)
from envs.scenes import load_bank, scene_model  # noqa: E402
from envs.search import SearchEnv  # noqa: E402
from rfusion_jax.config import load_config, with_sections  # noqa: E402

FAR = 0.05  # an estimate this far from the tag counts as a bad localization (m)
# Two items closer than this (m) touch, for `resting_on`: the settled banks' contacts penetrate
# by well under it (MuJoCo's soft contacts), items merely near one another stand further off.
CONTACT_GAP = 0.002
RESTING_COS = 0.5  # a contact whose normal lies within 60° of vertical carries the item above


def resting_on(scene, items, cfg, gap: float = CONTACT_GAP) -> np.ndarray:
    """(M, M) bool: [a, b] is True when active slot a rests on slot b in the settled scene:
    they touch (MuJoCo contacts with every geom's margin `gap`) with the contact normal from b
    to a within acos(`RESTING_COS`) of straight up."""
    m = len(np.asarray(scene.active))
    on = np.zeros((m, m), bool)
    if not np.any(np.asarray(scene.active)):
        return on
    model, qpos, active = scene_model(scene, items, cfg)
    model.geom_margin[:] = gap
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    for c in data.contact[:data.ncon]:
        g1, g2 = int(c.geom1) - 1, int(c.geom2) - 1          # geom 0 is the table
        if g1 < 0 or g2 < 0 or c.dist > gap:
            continue
        up = float(c.frame[2])                              # normal from geom1 to geom2
        a, b = active[g1], active[g2]
        if up >= RESTING_COS:
            on[b, a] = True
        elif up <= -RESTING_COS:
            on[a, b] = True
    return on


def uncover_picks(scene, items, target: int, cfg) -> int:
    """1 + the slots resting on `target` directly or transitively (`resting_on`): the picks
    of a method that lifts each of them off before the target (module docstring)."""
    on = resting_on(scene, items, cfg)
    above, frontier = set(), [target]
    while frontier:
        b = frontier.pop()
        for a in np.flatnonzero(on[:, b]):
            if int(a) != target and int(a) not in above:
                above.add(int(a))
                frontier.append(int(a))
    return 1 + len(above)


def empty_reason(scene, grasp, cfg) -> str:
    """Why a grasp lifted nothing, in `envs.retrieval.held_object`'s terms (module docstring)."""
    if not bool(np.asarray(grasp.valid)):
        return "invalid"
    r = cfg.retrieval
    g = jax.tree.map(jnp.asarray, grasp)
    g = g.replace(width=jnp.minimum(g.width, cfg.grasp.stroke))
    line = closing_line(g, r.closing_samples, r.grip_compliance)
    top, bottom, hit = (np.asarray(a) for a in vertical_extent(scene, line[:, :2]))
    z = float(g.centre[2])
    height = np.max(np.where(hit & (top > z), top, -np.inf), axis=1)
    if not np.isfinite(height).any():
        return "nothing"
    first = int(np.argmax(height))
    inside = hit[first] & (top[first] >= z) & (bottom[first] <= z)
    return "no_fit" if inside.any() else "blocked"


def failure_mode(m: dict, ever_held: bool, held_unverified: bool, final_error: float,
                 cap: int, reasons: list[str]) -> str:
    """The failure mode of a failed episode (module docstring)."""
    if held_unverified:
        return "held_not_verified"
    if m["target_lost"]:
        return "lost_off_table"
    far = "_far" if final_error > FAR else ""   # NaN (vision-only, no estimate): never far
    if m["aborted"]:
        return "aborted" + (far or ":" + max(sorted(set(reasons)), key=reasons.count))
    if m["attempts"] >= cap:
        return "max_picks" + far
    return "other"


def grasp_rows(events: list[dict], target: int, cfg) -> list[dict]:
    return [{"held": int(e["held"]), "is_target": int(e["held"]) == target,
             "empty": (empty_reason(e["scene"], e["grasp"], cfg)   # unchanged when empty
                       if int(e["held"]) == NO_ITEM else None),
             "verified": bool(e.get("verified", False)),
             "absent_check": "absent_reading" in e,
             "centre": [round(float(x), 4) for x in np.asarray(e["grasp"].centre)],
             "width": round(float(e["grasp"].width), 4),
             "valid": bool(e["grasp"].valid),
             "estimate": [round(float(x), 4) for x in np.asarray(e["estimate"])]}
            for e in events if e["kind"] == "grasp"]


def episode_row(state, events, tag0, estimate0, cfg, uses_estimate: bool) -> dict:
    m = episode_metrics(state)
    t = state.target
    grasps = grasp_rows(events, t, cfg)
    ever_held = any(g["is_target"] for g in grasps)
    held_unverified = any(g["is_target"] and not g["verified"] for g in grasps)
    final_error = float(np.linalg.norm(np.asarray(state.estimate) - np.asarray(state.task.tag))
                        ) if uses_estimate else float("nan")
    row = {**{k: (bool(v) if isinstance(v, (bool, np.bool_)) else v) for k, v in m.items()},
           "first_error": float(np.linalg.norm(np.asarray(estimate0) - np.asarray(tag0))),
           "final_error": final_error, "ever_held": ever_held,
           "held_unverified": held_unverified,
           "grasps": grasps}
    if not m["success"]:
        row["mode"] = failure_mode(m, ever_held, held_unverified, final_error,
                                   cfg.retrieval.max_picks,
                                   [g["empty"] for g in grasps if g["empty"]])
    return row


def diagnose(bank, path, args, renv, localize, view, plan) -> None:
    """Every episode of `bank` by every method in args.methods; prints failures and writes
    args.out/CATEGORY.json."""
    n = bank.num_scenes if args.scenes is None else min(args.scenes, bank.num_scenes)
    keys = list(bank_episode_keys(args.seed, 0, n))
    methods = [m for m in args.methods.split(",") if m]
    out = {"bank": str(path), "category": bank.category, "seed": args.seed, "scenes": n,
           "uncover_picks": [], **{m: [] for m in methods}}
    t0 = time.perf_counter()
    for i in range(n):
        task = bank.task(i)
        target = int(bank.target[i])
        estimate = localize(keys[i], task) if methods else None
        active = int(np.asarray(task.scene.active).sum())
        bound = uncover_picks(task.scene, bank.item[i], target, renv.cfg)
        out["uncover_picks"].append(bound)
        for method in methods:
            state = renv.reset(task, bank.item[i], target, estimate)
            if method == "rfusion":
                state, events = run_retrieval(renv, keys[i], state, localize, view, plan)
            else:
                state, events = run_mechanical_search(renv, keys[i], state, view, plan)
            row = episode_row(state, events, np.asarray(task.tag), estimate, renv.cfg,
                              uses_estimate=method == "rfusion")
            row.update(scene=i, distractors=active - 1, uncover_picks=bound)
            out[method].append(row)
            if not row["success"]:
                print(f"scene {i:2d} {method}: FAIL {row['mode']} picks {row['picks']} "
                      f"attempts {row['attempts']} err {100 * row['first_error']:.1f}->"
                      f"{100 * row['final_error']:.1f} cm", flush=True)
        print(f"scene {i:2d} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    for method in methods:
        rows = out[method]
        modes: dict[str, int] = {}
        for r in rows:
            if not r["success"]:
                modes[r["mode"]] = modes.get(r["mode"], 0) + 1
        picks = np.array([r["picks"] for r in rows if r["success"]], float)
        out[f"{method}_summary"] = {
            "n": len(rows), "successes": int(sum(r["success"] for r in rows)),
            "median_picks": float(np.median(picks)) if picks.size else None,
            "p90_picks": float(np.percentile(picks, 90)) if picks.size else None,
            "median_uncover_picks": float(np.median([r["uncover_picks"] for r in rows])),
            "below_uncover_picks": int(sum(r["success"] and r["picks"] < r["uncover_picks"]
                                           for r in rows)),
            "failure_modes": modes}
        print(method, json.dumps(out[f"{method}_summary"]))
    print(f"uncover_picks: median {np.median(out['uncover_picks']):.1f}, counts of 1, 2, ... "
          f"{np.bincount(out['uncover_picks']).tolist()[1:]}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{bank.category}.json").write_text(json.dumps(out, indent=1) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bank", required=True, type=Path, nargs="+")
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", type=Path, default=REPO / "checkpoints" / "policy.msgpack")
    ap.add_argument("--ggcnn", type=Path, default=REPO / "checkpoints" / "ggcnn.msgpack")
    ap.add_argument("--methods", default="rfusion,vision_only")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    pcfg, qnet, qparams, _ = load_policy(args.policy)
    pcfg = with_sections(pcfg, load_config(REPO / "configs" / "default.yaml"), GRASPING)
    view, plan = grasp_planner(pcfg, *load_ggcnn(args.ggcnn, pcfg)[:2])
    localize = policy_localizer(SearchEnv(pcfg), greedy_policy(qnet, qparams))
    renv = RetrievalEnv(pcfg, grasp_intrinsics(pcfg))
    for path in args.bank:
        diagnose(load_bank(path), path, args, renv, localize, view, plan)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
