"""Search-environment throughput: vectorized JAX steps against a sequential numpy reference.

    python benchmarks/env.py [--bank data/train.npz] [--batches 1 16 256 1024] [--out FILE]
    python benchmarks/env.py --batches 1024 4096 16384 --no-reference     # on a GPU

For each batch size: compile time of `reset` and of `step` (jit of vmap, separately), steps per
second of a jitted `lax.scan` of `--steps` auto-resetting steps with random actions (warm-up
excluded, best of `--repeats`), and the bytes of state per environment. Then, in the same run,
a sequential reference that steps one environment at a time with the same work in plain numpy
and scipy, rendering with MuJoCo's C ray caster (`mj_multiRay`), as a non-vectorized simulator
does; the ratio of the two rates is reported. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.scenes import load_bank
from envs.search import SearchEnv, antennas, auto_reset, camera_pose, range_with_rotation
from rfusion_jax.camera import pixel_rays
from rfusion_jax.config import config_hash, load_config

ROOT = Path(__file__).resolve().parents[1]


def state_bytes(state) -> int:
    """Bytes of one environment's state (leading batch axis divided out)."""
    leaves = jax.tree.leaves(state)
    batch = leaves[0].shape[0]
    return sum(x.nbytes for x in leaves) // batch


def jax_case(env: SearchEnv, bank, batch: int, steps: int, repeats: int, seed: int) -> dict:
    key = jax.random.PRNGKey(seed)
    scenes, targets = bank.episodes()
    rng = np.random.default_rng(seed)
    pick = lambda: rng.integers(len(scenes), size=batch)
    tasks = bank.tasks(scenes[(i := pick())], targets[i])
    next_tasks = bank.tasks(scenes[(j := pick())], targets[j])
    reset = jax.jit(jax.vmap(env.reset))
    step = auto_reset(env)

    def run(key, state, tasks_next):
        def body(state, k):
            k_act, k_step = jax.random.split(k)
            actions = jax.random.randint(k_act, (batch,), 0, env.num_actions)
            state, _, reward, done, _ = jax.vmap(step)(jax.random.split(k_step, batch), state,
                                                      actions, tasks_next)
            return state, jnp.sum(done)
        return jax.lax.scan(body, state, jax.random.split(key, steps))

    run = jax.jit(run)
    keys = jax.random.split(key, batch)
    t0 = time.perf_counter()
    reset_c = reset.lower(keys, tasks).compile()
    reset_compile = time.perf_counter() - t0
    state, _ = reset_c(keys, tasks)
    one_step = jax.jit(jax.vmap(env.step))
    t0 = time.perf_counter()
    one_step.lower(keys, state, jnp.zeros(batch, jnp.int32)).compile()
    step_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_c = run.lower(key, state, next_tasks).compile()
    run_compile = time.perf_counter() - t0
    jax.block_until_ready(run_c(key, state, next_tasks))  # warm-up
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run_c(jax.random.fold_in(key, r), state, next_tasks))
        times.append(time.perf_counter() - t0)
    best = min(times)
    return {"batch": batch, "steps_per_second": batch * steps / best,
            "reset_compile_s": round(reset_compile, 2), "step_compile_s": round(step_compile, 2),
            "scan_compile_s": round(run_compile, 2), "state_bytes_per_env": state_bytes(state)}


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
    ap.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    ap.add_argument("--set", action="append", default=["fusion.voxel_size=0.02"],
                    metavar="KEY=VALUE", help="(default: fusion.voxel_size=0.02, training's)")
    ap.add_argument("--bank", default=str(ROOT / "data/train.npz"))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 1024])
    ap.add_argument("--steps", type=int, default=16, help="steps per timed scan")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-steps", type=int, default=30)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)
    env = SearchEnv(cfg)
    bank = load_bank(args.bank)
    out = {"benchmark": "env", "backend": jax.default_backend(),
           "device": str(jax.devices()[0]), "config_hash": config_hash(cfg),
           "voxel_size_m": cfg.fusion.voxel_size, "voxels": env.grid.num_voxels,
           "image": [cfg.camera.width, cfg.camera.height], "max_objects": bank.max_objects,
           "cases": []}
    for batch in args.batches:
        out["cases"].append(jax_case(env, bank, batch, args.steps, args.repeats, args.seed))
        print(json.dumps(out["cases"][-1]), flush=True)
    if not args.no_reference:
        out["sequential_reference"] = reference_case(env, bank, args.reference_steps, args.seed)
        best = max(c["steps_per_second"] for c in out["cases"])
        out["speed_ratio_best_batch_over_reference"] = (
            best / out["sequential_reference"]["steps_per_second"])
    text = json.dumps(out, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return out


if __name__ == "__main__":
    main()
