"""Vision throughput: depth images/s and carve + fuse + cluster/s over a batch of scenes.

    python benchmarks/vision.py                      # CPU, batch 1024
    python benchmarks/vision.py --batch 16384 --out vision_gpu.json

Scenes are built from arrays (no MuJoCo): `--objects` random primitives of every type on the
table and one camera 0.4-0.6 m above it. Prints one JSON object: per case the compile time,
the best steady-state time of `--repeats` calls (warm-up excluded, block_until_ready), the rate,
and XLA's cost analysis where the backend reports it. The batch runs as `lax.map` over chunks of
`--chunk` vmapped scenes, and XLA counts a loop body once: its `flops` and `bytes_accessed` are
per chunk, so divide by the chunk for per-scene cost.

Measured (2026-12): 2-core CPU, batch 1024: 374 / 40 images/s at 64x40 / 160x96, 69 carve +
fuse + cluster/s at 2 cm. H100, batch 16384, chunk 1024: 210k / 34k images/s, 20k/s at 2 cm.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rfusion_jax.camera import look_at, render_depth  # noqa: E402
from rfusion_jax.cloud import carve, empty_grid  # noqa: E402
from rfusion_jax.fusion import candidate_mask, masked_kmeans  # noqa: E402
from rfusion_jax.rf import round_trip_distance  # noqa: E402
from rfusion_jax.types import Intrinsics, RangeReading, Scene, VoxelGrid  # noqa: E402

TYPES = np.array([2, 3, 4, 5, 6], np.int32)


def random_scenes(rng: np.random.Generator, batch: int, objects: int) -> Scene:
    """`batch` scenes of `objects` random primitives resting roughly on the table."""
    def rotations(n):
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        w, x, y, z = q.T
        return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                        -1).reshape(n, 3, 3)
    n = batch * objects
    size = rng.uniform(0.02, 0.07, (n, 3))
    pos = rng.uniform([-0.3, -0.4, 0.0], [0.3, 0.4, 0.12], (n, 3))
    return Scene(geom_type=TYPES[rng.integers(len(TYPES), size=n)].reshape(batch, objects),
                 size=size.reshape(batch, objects, 3).astype(np.float32),
                 pos=pos.reshape(batch, objects, 3).astype(np.float32),
                 rot=rotations(n).reshape(batch, objects, 3, 3).astype(np.float32),
                 active=rng.uniform(size=(batch, objects)) < 0.9,
                 table_active=np.ones(batch, bool), table_half=np.zeros((batch, 2), np.float32))


def random_cameras(rng, batch):
    pos = rng.uniform([-0.25, -0.35, 0.4], [0.25, 0.35, 0.6], (batch, 3))
    target = rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.0], (batch, 3))
    rot = np.stack([np.asarray(look_at(p, t)) for p, t in zip(pos[:64], target[:64])])
    rot = rot[np.arange(batch) % 64]
    return pos.astype(np.float32), rot.astype(np.float32)


def batched(f, chunk):
    """f over the leading axis: vmap within chunks of `chunk`, sequential across chunks."""
    return jax.jit(lambda *xs: jax.lax.map(lambda x: f(*x), xs, batch_size=chunk))


def cost(compiled) -> dict:
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return {"flops": float(ca.get("flops", float("nan"))),
                "bytes_accessed": float(ca.get("bytes accessed", float("nan")))}
    except Exception as e:  # cost analysis is backend-dependent
        return {"cost_analysis_error": str(e)}


def time_case(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, min(times), float(np.median(times)), cost(compiled)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024, help="scenes per call (default 1024)")
    p.add_argument("--chunk", type=int, default=0,
                   help="scenes vmapped together inside a call (default: 8 on CPU, 512 on "
                        "GPU; 4096 at 160x96 exceeds an H100's 80 GB)")
    p.add_argument("--objects", type=int, default=16, help="primitive slots per scene")
    p.add_argument("--voxel", type=float, default=0.02, help="voxel edge for carving (m)")
    p.add_argument("--readings", type=int, default=4, help="range readings per scene")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per case")
    p.add_argument("--sizes", default="64x40,160x96", help="depth image sizes WxH")
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    backend = jax.default_backend()
    chunk = min(a.batch, a.chunk or (8 if backend == "cpu" else 512))
    rng = np.random.default_rng(0)
    scenes = jax.tree.map(jnp.asarray, random_scenes(rng, a.batch, a.objects))
    cam_pos, cam_rot = map(jnp.asarray, random_cameras(rng, a.batch))
    result = {"backend": backend, "device": str(jax.devices()[0].device_kind),
              "jax": jax.__version__, "python": platform.python_version(), "batch": a.batch,
              "chunk": chunk, "objects": a.objects, "cases": {}}

    for wh in a.sizes.split(","):
        w, h = map(int, wh.split("x"))
        intr = Intrinsics.d415(w, h)
        fn = batched(lambda s, p_, r: render_depth(s, p_, r, intr), chunk)
        c, best, med, ca = time_case(fn, (scenes, cam_pos, cam_rot), a.repeats)
        result["cases"][f"render_depth_{w}x{h}"] = {
            "compile_s": round(c, 3), "best_s": best, "median_s": med,
            "images_per_s": a.batch / best, "rays_per_s": a.batch * w * h / best,
            "ray_slot_tests_per_s": a.batch * w * h * a.objects / best, **ca}

    # carve + fuse + cluster: one view's depth carves the grid, Eq. 2 on the readings, k-means
    intr = Intrinsics.d415(64, 40)
    grid = VoxelGrid(bounds=((-0.35, -0.5, 0.0), (0.35, 0.5, 0.3)), resolution=a.voxel)
    depths = batched(lambda s, p_, r: render_depth(s, p_, r, intr), chunk)(scenes, cam_pos,
                                                                          cam_rot)
    n = a.readings
    tags = jnp.asarray(rng.uniform([-0.2, -0.3, 0.02], [0.2, 0.3, 0.1], (a.batch, 3)), jnp.float32)
    mids = jnp.asarray(rng.uniform([-0.3, -0.4, 0.35], [0.3, 0.4, 0.5], (a.batch, n, 3)),
                       jnp.float32)
    tx, rx = mids + jnp.array([0.04, 0, 0]), mids - jnp.array([0.04, 0, 0])
    rt = jax.vmap(jax.vmap(round_trip_distance, (None, 0, 0)))(tags, tx, rx)
    readings = RangeReading(round_trip=rt, snr_db=jnp.zeros_like(rt), valid=jnp.ones_like(rt, bool))
    keys = jax.random.split(jax.random.key(0), a.batch)
    plane = jnp.array([0.0, 0.0, 1.0, 0.0])

    def carve_fuse_cluster(depth, p_, r, tx_, rx_, rd, key):
        possible = carve(grid, empty_grid(grid), depth, intr, p_, r, plane)
        centres_v = jnp.asarray(grid.centres())
        mask = candidate_mask(possible, centres_v, tx_, rx_, rd, 0.035, a.voxel, 1)
        centres, valid = masked_kmeans(key, centres_v, mask, 4, 10)
        return jnp.sum(possible), jnp.sum(mask), centres, valid

    fn = batched(carve_fuse_cluster, chunk)
    args = (depths, cam_pos, cam_rot, tx, rx, readings, keys)
    c, best, med, ca = time_case(fn, args, a.repeats)
    result["cases"][f"carve_fuse_cluster_{a.voxel * 100:g}cm"] = {
        "compile_s": round(c, 3), "best_s": best, "median_s": med,
        "scenes_per_s": a.batch / best, "voxels": grid.num_voxels, "grid": grid.shape,
        "voxel_updates_per_s": a.batch * grid.num_voxels / best, **ca}
    text = json.dumps(result, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
