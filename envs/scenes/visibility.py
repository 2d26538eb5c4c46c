"""Visibility: whether the target can be seen from the camera poses above (NLOS / LOS, §7), by ray
casting with `rfusion_jax.camera.ray_scene`.

Offers `target_visibility`, the `camera_positions` grid it is tested from, and `view_cone_cos`.
"""

from __future__ import annotations

import numpy as np

from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_SPHERE,
    Scene,
)


def camera_positions(cfg) -> np.ndarray:
    """(2 G², 3) camera positions: a G x G grid over the reach box's bottom and top faces."""
    lo, hi, g = cfg.workspace.reach_lower, cfg.workspace.reach_upper, cfg.scenes.camera_grid
    xs, ys = np.linspace(lo[0], hi[0], g), np.linspace(lo[1], hi[1], g)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.concatenate([np.column_stack([grid, np.full(len(grid), z)])
                           for z in (lo[2], hi[2])]).astype(np.float32)


def view_cone_cos(cfg) -> float:
    """cos of the widest angle off straight down that a top-down camera sees at some yaw."""
    tx = np.tan(np.radians(cfg.camera.hfov_deg) / 2)
    ty = np.tan(np.radians(cfg.camera.vfov_deg) / 2)
    return float(np.cos(np.arctan(np.hypot(tx, ty))))


def _interior_points(rng, geom_type: int, size: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) points inside the primitive (its own frame), shrunk by 10% towards the centre."""
    if geom_type == GEOM_BOX:
        return 0.9 * rng.uniform(-1, 1, (n, 3)) * size
    if geom_type == GEOM_SPHERE:
        d = rng.standard_normal((n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return 0.9 * size[0] * d * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    r, h = size[0], size[1]
    out = []
    while len(out) < n:  # capsule: rejection from its bounding box
        p = rng.uniform(-1, 1, 3) * np.array([r, r, h + r])
        if np.hypot(p[0], p[1]) ** 2 + max(abs(p[2]) - h, 0.0) ** 2 <= r * r:
            out.append(p)
    return 0.9 * np.asarray(out)


_VIS_FN = None


def _visibility_fn():
    global _VIS_FN
    if _VIS_FN is None:
        import jax
        import jax.numpy as jnp

        from rfusion_jax.camera import ray_scene

        @jax.jit
        def vis(scene, target, cams, points, cone_cos):
            slot = jnp.arange(scene.active.shape[0])
            others = scene.replace(active=scene.active & (slot != target))
            alone = scene.replace(active=slot == target, table_active=jnp.zeros((), bool))

            def ray(c, p):
                d = p - c
                t_target, t_other = ray_scene(alone, c, d), ray_scene(others, c, d)
                in_view = -d[2] >= cone_cos * jnp.linalg.norm(d)
                return jnp.isfinite(t_target) & (t_target <= t_other) & in_view

            return jax.vmap(jax.vmap(ray, (None, 0)), (0, None))(cams, points)
        _VIS_FN = vis
    return _VIS_FN


def target_visibility(scene: Scene, target: int, cams: np.ndarray, rng, cfg) -> np.ndarray:
    """(C, P) bool: from camera c, the ray to interior point p of the target meets the target
    before anything else, within a top-down camera's field of view (at the best yaw).

    Args:
      scene: the settled `Scene`.
      target: the target's slot.
      cams: (C, 3) camera positions (m, world), e.g. `camera_positions(cfg)`.
      rng: numpy `Generator` drawing the P = scenes.visibility_points interior points.
      cfg: the whole config (scenes.visibility_points, camera field of view).

    Returns:
      (C, P) bool numpy array.
    """
    import jax
    import jax.numpy as jnp
    local = _interior_points(rng, int(scene.geom_type[target]), np.asarray(scene.size[target]),
                             cfg.scenes.visibility_points)
    points = np.asarray(scene.pos[target]) + local @ np.asarray(scene.rot[target]).T
    s = jax.tree.map(jnp.asarray, scene)
    return np.asarray(_visibility_fn()(s, jnp.asarray(target), jnp.asarray(cams, jnp.float32),
                                       jnp.asarray(points, jnp.float32), view_cone_cos(cfg)))
