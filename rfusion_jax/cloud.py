"""The dense point cloud of §3 Step 2 (Fig. 3b-c): the table plane and multi-view voxel carving.

The paper fills the space between the observed surface and the largest plane (the table) and
extends that plane beyond the field of view. Here that is made exact and multi-view on a fixed
voxel grid: a voxel is *possible* (may hold the tag) unless some camera saw through it, i.e. it
lies in front of the surface that camera observed, or it lies below the table.

Discretisation: a voxel is classified by its centre c. It is carved by a view when c projects
into the image onto a pixel with a valid depth z_obs and its depth satisfies
z_c < z_obs - margin, with margin = half the voxel diagonal √3·h/2 by default: the whole cell
is then in front of the depth z_obs (on its pixel's ray), so a surface point inside the cell can
not have produced that return, and depth noise up to the margin does not carve occupied cells.

Offers the grid (`voxel_grid_from_config`, `voxel_centres`, `empty_grid`, `masked_box`), the
table plane (`fit_table_plane`, RANSAC with nothing below the table; `plane_distance`,
`TABLE_PRIOR`) and carving (`carve`, from `view_keep` and `above_plane`, with `carve_margin`).
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.camera import to_frame
from rfusion_jax.config import FusionConfig, WorkspaceConfig
from rfusion_jax.types import Intrinsics, VoxelGrid

TABLE_PRIOR = (0.0, 0.0, 1.0, 0.0)  # n·x + c = 0 with n = +z, c = 0: the world's table z = 0


def voxel_grid_from_config(workspace: WorkspaceConfig, fusion: FusionConfig) -> VoxelGrid:
    """The workspace box at the configured voxel edge (1 cm: 70 x 100 x 30 voxels)."""
    return VoxelGrid(bounds=(tuple(workspace.lower), tuple(workspace.upper)),
                     resolution=float(fusion.voxel_size))


def _axis_centres(grid: VoxelGrid) -> list[jax.Array]:
    """The voxel-centre coordinates along each grid axis, (n_x,), (n_y,), (n_z,) float32."""
    return [lo + (jnp.arange(n) + 0.5).astype(jnp.float32) * grid.resolution
            for lo, n in zip(grid.bounds[0], grid.shape)]


def voxel_centres(grid: VoxelGrid) -> jax.Array:
    """(V, 3) float32 voxel centres in flat order, built from iotas inside the program rather than
    folded in as a constant (`VoxelGrid.centres()` is the numpy original, for host code)."""
    x, y, z = _axis_centres(grid)
    nx, ny, nz = grid.shape
    return jnp.stack([jnp.broadcast_to(x[:, None, None], (nx, ny, nz)),
                      jnp.broadcast_to(y[None, :, None], (nx, ny, nz)),
                      jnp.broadcast_to(z[None, None, :], (nx, ny, nz))], -1).reshape(-1, 3)


def masked_box(grid: VoxelGrid, mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array,
                                                         jax.Array]:
    """The mean, lowest and highest centre of the voxels in `mask` (V,), per axis, and whether
    any is set; read off the grid's per-axis counts rather than the (V, 3) centres, so it costs
    three reductions of the mask. With an empty mask all three are 0 (finite), flagged."""
    chex.assert_shape([mask], (grid.num_voxels,))
    m = mask.reshape(grid.shape)
    counts = [jnp.sum(m, axis=axes, dtype=jnp.int32) for axes in ((1, 2), (0, 2), (0, 1))]
    n = jnp.sum(counts[0])
    ok = n > 0
    mean, lo, hi = [], [], []
    for c, count in zip(_axis_centres(grid), counts):
        seen = count > 0
        mean.append(jnp.sum(c * count) / jnp.maximum(n, 1))
        lo.append(jnp.min(jnp.where(seen, c, jnp.inf)))
        hi.append(jnp.max(jnp.where(seen, c, -jnp.inf)))
    zero = lambda v: jnp.where(ok, jnp.stack(v), 0.0)
    return zero(mean), zero(lo), zero(hi), ok


def empty_grid(grid: VoxelGrid) -> jax.Array:
    """The grid state before any view: every voxel possible, (V,) bool."""
    return jnp.ones((grid.num_voxels,), bool)


def _plane_through(p: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Plane (n, c) with ‖n‖ = 1 through three points p (3, 3), and whether they span one."""
    n = jnp.cross(p[1] - p[0], p[2] - p[0])
    norm = jnp.linalg.norm(n)
    ok = norm > 1e-9
    n = jnp.where(ok, n / jnp.where(ok, norm, 1.0), jnp.array([0.0, 0.0, 1.0]))
    return n, -jnp.dot(n, p[0]), ok


def _orient_up(n: jax.Array, c: jax.Array) -> jax.Array:
    """(n, c) as one (4,) array with n_z >= 0 (the normal points up, out of the table)."""
    s = jnp.where(n[2] < 0, -1.0, 1.0)
    return jnp.concatenate([s * n, (s * c)[None]])


# A table hypothesis loses BELOW_WEIGHT inliers for each valid point more than BELOW_MARGIN
# thresholds under it, measured vertically (a steep plane has half the view under it): nothing
# lies under the table, while a box's top has the table around the box under it (noise and a
# hypothesis' tilt keep table points within a few thresholds).
BELOW_WEIGHT = 10.0
BELOW_MARGIN = 3.0
# The table is within this of horizontal in the world frame (piles rest on it; the robot's base
# is on it): steeper hypotheses, a box's side or a plane that cuts a top's edge and the table,
# never compete.
MAX_TILT_DEG = 30.0


def _tls_plane(pts: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The plane through the centroid of the points with weight w (N,) in {0, 1}, normal to
    their flattest axis (total least squares): (plane (4,) with n_z >= 0, ok)."""
    count = jnp.sum(w)
    centroid = jnp.sum(pts * w[:, None], axis=0) / jnp.maximum(count, 1.0)
    centred = (pts - centroid) * w[:, None]
    evals, evecs = jnp.linalg.eigh(centred.T @ centred / jnp.maximum(count, 1.0))
    n = evecs[:, 0]
    ok = (count >= 3) & (evals[1] > 1e-12) & jnp.all(jnp.isfinite(evecs))
    return _orient_up(n, -jnp.dot(n, centroid)), ok


def fit_table_plane(key: jax.Array, points: jax.Array, valid: jax.Array, hypotheses: int = 64,
                    threshold: float = 0.01, refits: int = 2,
                    below_weight: float = BELOW_WEIGHT) -> tuple[jax.Array, jax.Array]:
    """The table (§3 Step 2): the largest plane with nothing under it, by RANSAC and
    least-squares refits.

    Each of `hypotheses` (static) hypotheses is the plane through three valid points: half of
    them drawn uniformly, half from the lowest quarter of the valid points (world z), so that a
    table seen only around a box whose top fills a close view is still drawn. A hypothesis
    scores its inliers (within `threshold`) less `below_weight` per valid point further than
    `BELOW_MARGIN` thresholds below it (vertically): the paper's "largest plane", except that a
    box's top has the table under it; hypotheses tilted more than `MAX_TILT_DEG` from
    horizontal do not compete. The winner is refit to its inliers by total least squares, then
    `refits` (static) times to the inliers of the refit plane: a hypothesis through three noisy
    points is tilted and holds only part of the table, and near-equal winners (which the
    rounding of two compiled programs may pick between) end on one plane. The table is taken
    to be the lowest surface in view (true of the simulated one, which is unbounded).

    Args:
      key: PRNG key.
      points: (N, 3) world points (e.g. from `deproject`).
      valid: (N,) bool.
      hypotheses, threshold: `fusion.ransac_hypotheses`, `ransac_threshold` (m).
      refits, below_weight: see above (below_weight 0: the paper's largest plane).

    Returns:
      plane (4,) = (n, c) with n·x + c = 0, ‖n‖ = 1, n_z >= 0; and ok: at least three inliers
      spanning a plane. When not ok the plane is `TABLE_PRIOR` (z = 0): finite, flagged.
    """
    chex.assert_rank([points, valid], [2, 1])
    valid = valid & jnp.all(jnp.isfinite(points), axis=-1)
    pts = jnp.where(valid[:, None], points, 0.0)
    # Three valid points per hypothesis: the r-th valid point (uniform) or the r-th lowest of
    # the lowest quarter, for uniform ranks r (no valid point: slot 0, flagged below).
    count = jnp.sum(valid, dtype=jnp.int32)
    k_all, k_low = jax.random.split(key)
    n_low = hypotheses // 2
    ranks_all = jax.random.randint(k_all, (hypotheses - n_low, 3), 0, jnp.maximum(count, 1))
    ranks_low = jax.random.randint(k_low, (n_low, 3), 0, jnp.maximum(count // 4, 1))
    by_valid = jnp.argsort(~valid, stable=True)   # the valid points first, in order
    by_height = jnp.argsort(jnp.where(valid, pts[:, 2], jnp.inf), stable=True)
    idx = jnp.concatenate([by_valid[ranks_all], by_height[ranks_low]])
    normals, offsets, ok_h = jax.vmap(_plane_through)(pts[idx])
    up = jax.vmap(_orient_up)(normals, offsets)  # normals up: "below" is n·x + c < 0
    signed = pts @ up[:, :3].T + up[:, 3]                              # (N, hypotheses)
    inliers = (jnp.abs(signed) < threshold) & valid[:, None]
    below = (signed < -BELOW_MARGIN * threshold * up[:, 2]) & valid[:, None]  # vertically
    score = jnp.sum(inliers, axis=0) - below_weight * jnp.sum(below, axis=0)
    level = up[:, 2] >= math.cos(math.radians(MAX_TILT_DEG))
    best = inliers[:, jnp.argmax(jnp.where(ok_h & level, score, -jnp.inf))]
    plane, ok = _tls_plane(pts, best.astype(points.dtype))
    for _ in range(refits):
        again = valid & (jnp.abs(plane_distance(plane, pts)) < threshold)
        refit, refit_ok = _tls_plane(pts, again.astype(points.dtype))
        plane = jnp.where(ok & refit_ok, refit, plane)
    return jnp.where(ok, plane, jnp.array(TABLE_PRIOR, points.dtype)), ok


def plane_distance(plane: jax.Array, x: jax.Array) -> jax.Array:
    """Signed distance n·x + c of points x (..., 3) to a (4,) plane; positive above."""
    return x @ plane[:3] + plane[3]


def carve_margin(grid: VoxelGrid) -> float:
    """Default carving margin: half a voxel diagonal, √3·h/2."""
    return 0.5 * math.sqrt(3.0) * grid.resolution


def view_keep(grid: VoxelGrid, depth: jax.Array, intrinsics: Intrinsics, cam_pos: jax.Array,
              cam_rot: jax.Array, margin: float | None = None) -> jax.Array:
    """(V,) bool: the voxels that one view leaves possible (not seen through).

    A voxel is seen through (False) when its centre lies in front of the camera, projects to a
    pixel (u, v) inside the image (nearest pixel centre) whose depth z_obs is valid (> 0), and
    its z-depth is less than z_obs - margin. Everything else (outside the view, behind the
    surface, on pixels without a return) stays True.

    Args:
      grid: the static voxel grid (V voxels; bounds from workspace, edge fusion.voxel_size).
      depth: (H, W) z-depth image of this view (m), 0 where invalid.
      intrinsics: the camera's pinhole intrinsics (H = height, W = width).
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      margin: depth margin (m); None: half a voxel diagonal (`carve_margin`).

    Returns:
      (V,) bool, False for the voxels this view sees through.
    """
    chex.assert_shape([depth], (intrinsics.height, intrinsics.width))
    margin = carve_margin(grid) if margin is None else margin
    rel = voxel_centres(grid) - cam_pos
    x, y, z = to_frame(cam_rot, [rel[:, k] for k in range(3)])          # optical frame Rᵀ(c − p)
    in_front = z > 1e-6
    z_safe = jnp.where(in_front, z, 1.0)
    u = jnp.round(intrinsics.fx * x / z_safe + intrinsics.cx)
    v = jnp.round(intrinsics.fy * y / z_safe + intrinsics.cy)
    inside = in_front & (u >= 0) & (u <= intrinsics.width - 1) & (v >= 0) & \
        (v <= intrinsics.height - 1)
    ui = jnp.clip(u, 0, intrinsics.width - 1).astype(jnp.int32)
    vi = jnp.clip(v, 0, intrinsics.height - 1).astype(jnp.int32)
    z_obs = depth[vi, ui]
    seen_through = inside & (z_obs > 0) & jnp.isfinite(z_obs) & (z < z_obs - margin)
    return ~seen_through


def above_plane(grid: VoxelGrid, plane: jax.Array) -> jax.Array:
    """(V,) bool: voxels whose cell reaches above the plane (centre distance > -support).

    The support of a cube of edge h along the unit normal n is h/2 · (|n_x| + |n_y| + |n_z|):
    a cell lies wholly below the plane exactly when its centre is further below than that.
    """
    centres = voxel_centres(grid)
    support = 0.5 * grid.resolution * jnp.sum(jnp.abs(plane[:3]))
    return plane_distance(plane, centres) > -support


def carve(grid: VoxelGrid, possible: jax.Array, depth: jax.Array, intrinsics: Intrinsics,
          cam_pos: jax.Array, cam_rot: jax.Array, plane: jax.Array,
          margin: float | None = None) -> jax.Array:
    """The dense cloud after one more view (Fig. 3c, exact and multi-view).

    possible ∧ view_keep(view) ∧ above_plane(plane): voxels in front of the observed surface are
    free, voxels on or behind it and above the plane stay possible, and voxels outside the view
    keep their state, so over any number of views the possible volume only shrinks.

    Args:
      grid: the static voxel grid; `possible` is its (V,) bool state (start: `empty_grid`).
      depth: (H, W) z-depth image of this view, 0 where invalid.
      cam_pos, cam_rot: the camera pose of this view (world-from-optical).
      plane: (4,) table plane from `fit_table_plane` (or `TABLE_PRIOR`).
      margin: depth margin (m), default half a voxel diagonal (module docstring).
    """
    chex.assert_shape([possible], (grid.num_voxels,))
    keep = view_keep(grid, depth, intrinsics, cam_pos, cam_rot, margin)
    return possible & keep & above_plane(grid, plane)
