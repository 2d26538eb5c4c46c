"""Search-environment throughput, part by part, against a sequential numpy + MuJoCo reference.

    python benchmarks/env.py [--batches 16 256] [--out FILE]                    # CPU
    python benchmarks/env.py --batches 1024 8192 32768 --out FILE               # a GPU

For each batch size, every part of a search step as `jit(vmap(...))` over the batch (best of
`--repeats` calls after a warm-up, blocked on the result): `step` (`SearchEnv.step`), the
training step `auto_reset` with `train.reset_fraction` fresh starts per step and with one for
every environment (`full_reset`, what training paid before), `render_depth`, `fuse` (k-means and
trilateration), `carve`, `observation`, `shell` (Eq. 2 for one reading) and `reading` (the
range with gripper rotation). Each part reports ms per batch, environments (or images) per
second, its share of `step`, and XLA's cost analysis per environment (flops, bytes accessed;
XLA counts a loop body once, so parts with loops undercount) with the fraction of the card's
peak memory bandwidth that those bytes take at the measured time, where the card is known.
Compile times of `reset` and `step` are measured on their own. Then, in the same run, a
sequential reference steps one environment at a time with the same work in plain numpy and
scipy, rendering with MuJoCo's C ray caster (`mj_multiRay`), as a non-vectorized simulator
does; the ratio of each batch's `step` and `auto_reset` rates to it is reported. Prints one
JSON object; paths in it are relative to the repository.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.scenes import load_bank
from envs.search import (
    SearchEnv,
    antennas,
    auto_reset,
    camera_pose,
    range_with_rotation,
    resets_per_step,
)
from rfusion_jax.camera import pixel_rays, render_depth
from rfusion_jax.cloud import carve, voxel_centres
from rfusion_jax.config import config_hash, load_config
from rfusion_jax.fusion import add_reading

ROOT = Path(__file__).resolve().parents[1]
PEAK_BYTES_PER_S = {"NVIDIA H100 80GB HBM3": 3.35e12, "NVIDIA H200": 4.8e12}


def state_bytes(state) -> int:
    """Bytes of one environment's state (leading batch axis divided out)."""
    leaves = jax.tree.leaves(state)
    batch = leaves[0].shape[0]
    return sum(x.nbytes for x in leaves) // batch


def _time(compiled, args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))  # warm-up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _cost(compiled, batch: int) -> dict:
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
    except Exception:  # not every backend reports one
        return {}
    return {"xla_flops_per_env": round(cost.get("flops", 0.0) / batch),
            "xla_bytes_per_env": round(cost.get("bytes accessed", 0.0) / batch)}


def parts(env: SearchEnv, bank, batch: int, seed: int):
    """{part: (function, arguments)} over a batch of reset environments."""
    cfg = env.cfg
    scenes, targets = bank.episodes()
    rng = np.random.default_rng(seed)
    pick = lambda n: rng.integers(len(scenes), size=n)
    tasks = bank.tasks(scenes[(i := pick(batch))], targets[i])
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    state, _ = jax.jit(jax.vmap(env.reset))(keys, tasks)
    actions = jnp.asarray(rng.integers(env.num_actions, size=batch), jnp.int32)
    resets = resets_per_step(cfg.train.reset_fraction, batch)
    next_tasks = {r: bank.tasks(scenes[(j := pick(r))], targets[j]) for r in {resets, batch}}
    cam_pos, cam_rot = jax.vmap(lambda w, y: camera_pose(cfg, w, y))(state.wrist, state.yaw)
    c = cfg.camera
    render = jax.vmap(lambda s, p, r: render_depth(s, p, r, env.intrinsics, c.max_range))
    depth = jax.jit(render)(state.task.scene, cam_pos, cam_rot)
    tx, rx, _ = jax.vmap(lambda w, y: antennas(cfg, w, y))(state.wrist, state.yaw)
    reading = jax.vmap(lambda s, k: range_with_rotation(k, cfg, s.task.tag, s.task.tag_axis,
                                                        s.wrist, s.yaw)[0])(state, keys)
    return {
        "step": (jax.vmap(env.step), (keys, state, actions)),
        "auto_reset": (auto_reset(env), (keys[0], state, actions, next_tasks[resets])),
        "full_reset": (auto_reset(env), (keys[0], state, actions, next_tasks[batch])),
        "render_depth": (render, (state.task.scene, cam_pos, cam_rot)),
        "fuse": (jax.vmap(env._fuse), (keys, state)),
        "carve": (jax.vmap(lambda p, d, cp, cr, pl: carve(env.grid, p, d, env.intrinsics, cp,
                                                          cr, pl)),
                  (state.possible, depth, cam_pos, cam_rot, state.plane)),
        "observation": (jax.vmap(env.observation), (state,)),
        "shell": (jax.vmap(lambda v, t, r, rd: add_reading(v, voxel_centres(env.grid), t, r, rd,
                                                           env.tolerance)),
                  (state.violations, tx, rx, reading)),
        "reading": (jax.vmap(lambda s, k: range_with_rotation(k, cfg, s.task.tag, s.task.tag_axis,
                                                              s.wrist, s.yaw)), (state, keys)),
    }, state, resets


def jax_case(env: SearchEnv, bank, batch: int, repeats: int, seed: int) -> dict:
    fns, state, resets = parts(env, bank, batch, seed)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    t0 = time.perf_counter()
    jax.jit(jax.vmap(env.reset)).lower(keys, state.task).compile()
    reset_compile = time.perf_counter() - t0
    device = jax.devices()[0].device_kind
    out = {"batch": batch, "resets_per_step": resets, "reset_compile_s": round(reset_compile, 2),
           "state_bytes_per_env": state_bytes(state), "parts": {}}
    for name, (fn, args) in fns.items():
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        seconds = _time(compiled, args, repeats)
        part = {"ms": round(1e3 * seconds, 3), "per_s": round(batch / seconds),
                "compile_s": round(compile_s, 2), **_cost(compiled, batch)}
        if device in PEAK_BYTES_PER_S and "xla_bytes_per_env" in part:
            part["bandwidth_fraction"] = round(part["xla_bytes_per_env"] * batch / seconds
                                               / PEAK_BYTES_PER_S[device], 3)
        out["parts"][name] = part
        print(json.dumps({"batch": batch, name: part}), flush=True)
    step_ms = out["parts"]["step"]["ms"]
    for part in out["parts"].values():
        part["share_of_step"] = round(part["ms"] / step_ms, 3)
    out["step_compile_s"] = out["parts"]["step"]["compile_s"]
    out["reset_plus_step_compile_s"] = round(reset_compile + out["step_compile_s"], 2)
    return out


class SequentialReference:
    """One environment stepped at a time in numpy/scipy, rendering with MuJoCo's C ray caster.

    The same work as `SearchEnv.step`: a reading (JAX's sampler, called once per step, as a
    simulator calls its sensor model), a depth image, carving of the newest view, Eq. 2 for the
    newest reading, k-means on a sample of the candidates, robust trilateration.
    """

    def __init__(self, env: SearchEnv, task):
        import mujoco
        self.mujoco, self.env, self.cfg, self.task = mujoco, env, env.cfg, task
        self.model = mujoco.MjModel.from_xml_string(scene_mjcf(task.scene))
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.rays = pixel_rays(env.intrinsics).astype(np.float64)
        self.centres = env.grid.centres().astype(np.float64)
        self.possible = np.ones(len(self.centres), bool)
        self.violations = np.zeros(len(self.centres), np.int32)
        self.readings = []
        self.wrist = np.array([0.0, 0.0, 0.4])
        self.yaw = 0.0
        self.estimate = np.zeros(3)
        self.sample_range = jax.jit(lambda k, w, y: range_with_rotation(
            k, self.cfg, task.tag, task.tag_axis, w, y))
        self.rng = np.random.default_rng(0)

    def depth(self, cam_pos, cam_rot):
        m = self.mujoco
        vec = (self.rays @ cam_rot.T).reshape(-1)
        n = len(self.rays)
        geomid, dist = np.zeros(n, np.int32), np.zeros(n)
        m.mj_multiRay(self.model, self.data, cam_pos, vec, None, 1, -1, geomid, dist, None, n,
                      self.cfg.camera.max_range)
        return np.where((dist >= 0) & (dist <= self.cfg.camera.max_range), dist, 0.0)

    def step(self, action: int, key):
        from scipy.optimize import least_squares
        cfg, env = self.cfg, self.env
        lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
        self.wrist = np.clip(self.wrist + np.asarray(env.actions[action]), lo, hi)
        reading, yaw = self.sample_range(key, self.wrist, self.yaw)
        self.yaw = float(yaw)
        cam_pos, cam_rot = (np.asarray(x, np.float64) for x in camera_pose(cfg, self.wrist,
                                                                          self.yaw))
        depth = self.depth(cam_pos, cam_rot)
        local = (self.centres - cam_pos) @ cam_rot
        z = local[:, 2]
        intr = env.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(intr.fx * local[:, 0] / z + intr.cx)
            v = np.round(intr.fy * local[:, 1] / z + intr.cy)
        inside = (z > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        zi = np.zeros_like(z)
        zi[inside] = depth.reshape(-1)[(v[inside] * intr.width + u[inside]).astype(int)]
        margin = 0.5 * np.sqrt(3) * env.grid.resolution
        self.possible &= ~(inside & (zi > 0) & (z < zi - margin)) & (self.centres[:, 2] > -margin)
        tx, rx = (np.asarray(x, np.float64) for x in antennas(cfg, self.wrist, self.yaw)[:2])
        if bool(reading.valid):
            d = float(reading.round_trip)
            rt = (np.linalg.norm(self.centres - tx, axis=1)
                  + np.linalg.norm(self.centres - rx, axis=1))
            self.violations += np.abs(rt - d) >= env.tolerance
            self.readings.append((tx, rx, d))
        cand = self.possible & (self.violations <= cfg.fusion.max_outlier_readings)
        idx = np.flatnonzero(cand)
        if len(idx):
            sample = self.centres[self.rng.choice(idx, cfg.fusion.cluster_sample)]
            centres = sample[self.rng.choice(len(sample), cfg.fusion.k, replace=False)]
            for _ in range(cfg.fusion.kmeans_iters):
                lab = np.argmin(((sample[:, None] - centres[None]) ** 2).sum(-1), 1)
                centres = np.stack([sample[lab == j].mean(0) if np.any(lab == j) else centres[j]
                                    for j in range(cfg.fusion.k)])
        if len(self.readings) >= 3:
            t, r, d = map(np.array, zip(*self.readings))
            lower, upper = np.array(cfg.workspace.lower), np.array(cfg.workspace.upper)
            x0 = np.clip(self.centres[idx].mean(0) if len(idx) else self.estimate,
                         lower + 1e-6, upper - 1e-6)
            self.estimate = least_squares(
                lambda p: np.linalg.norm(p - t, axis=1) + np.linalg.norm(p - r, axis=1) - d,
                x0, bounds=(lower, upper), loss=cfg.localize.loss,
                f_scale=cfg.localize.loss_scale).x


def scene_mjcf(scene) -> str:
    """The Scene as an MJCF world of static primitives on a table plane."""
    import mujoco
    geoms = []
    for i in np.flatnonzero(np.asarray(scene.active)):
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.asarray(scene.rot[i], np.float64).reshape(-1))
        kind = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}[
            int(scene.geom_type[i])]
        size = " ".join(f"{s:.6f}" for s in np.asarray(scene.size[i]) if s > 0) or "0.01"
        pos = " ".join(f"{p:.6f}" for p in np.asarray(scene.pos[i]))
        geoms.append(f'<geom type="{kind}" size="{size}" pos="{pos}" '
                     f'quat="{" ".join(f"{q:.8f}" for q in quat)}"/>')
    return ('<mujoco><worldbody><geom type="plane" size="0 0 1"/>' + "".join(geoms)
            + "</worldbody></mujoco>")


def reference_case(env: SearchEnv, bank, steps: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    scenes, targets = bank.episodes()
    task = jax.tree.map(lambda x: x[0], bank.tasks(scenes[:1], targets[:1]))
    ref = SequentialReference(env, task)
    keys = jax.random.split(jax.random.PRNGKey(seed), steps + 1)
    ref.step(0, keys[0])  # warm-up (compiles the sensor model)
    t0 = time.perf_counter()
    for i in range(steps):
        ref.step(int(rng.integers(env.num_actions)), keys[i + 1])
    return {"steps_per_second": steps / (time.perf_counter() - t0), "steps": steps}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/train.yaml",
                    help="relative to the repository (default: the training run's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--bank", default="data/train.npz", help="relative to the repository")
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 256])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reference-steps", type=int, default=30)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    cfg = load_config(ROOT / args.config, args.set)
    env = SearchEnv(cfg)
    bank = load_bank(ROOT / args.bank)
    out = {"benchmark": "env", "backend": jax.default_backend(),
           "device": jax.devices()[0].device_kind, "config": args.config, "overrides": args.set,
           "bank": args.bank, "config_hash": config_hash(cfg),
           "voxel_size_m": cfg.fusion.voxel_size, "voxels": env.grid.num_voxels,
           "image": [cfg.camera.width, cfg.camera.height], "max_objects": bank.max_objects,
           "reset_fraction": cfg.train.reset_fraction, "cases": []}
    for batch in args.batches:
        out["cases"].append(jax_case(env, bank, batch, args.repeats, args.seed))
        _write(out, args.out)  # partial results survive a timeout
    if not args.no_reference:
        ref = reference_case(env, bank, args.reference_steps, args.seed)
        out["sequential_reference"] = ref
        for case in out["cases"]:
            case["step_over_reference"] = round(
                case["parts"]["step"]["per_s"] / ref["steps_per_second"], 2)
            case["auto_reset_over_reference"] = round(
                case["parts"]["auto_reset"]["per_s"] / ref["steps_per_second"], 2)
    print(_write(out, args.out))
    return out


def _write(out: dict, path: Path | None) -> str:
    text = json.dumps(out, indent=2)
    if path:
        path.write_text(text + "\n")
    return text


if __name__ == "__main__":
    main()
