"""Dense cloud (§3 Step 2): table-plane RANSAC and multi-view voxel carving."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rfusion_jax.camera import add_depth_noise, deproject, look_at, render_depth, top_down_rotation
from rfusion_jax.cloud import (
    MAX_TILT_DEG,
    TABLE_PRIOR,
    carve,
    carve_margin,
    empty_grid,
    fit_table_plane,
    masked_box,
    voxel_centres,
    voxel_grid_from_config,
)
from rfusion_jax.config import FusionConfig, WorkspaceConfig
from rfusion_jax.types import Intrinsics, Scene, VoxelGrid

INTR = Intrinsics.d415(64, 40)
GRID = VoxelGrid(bounds=((-0.35, -0.5, 0.0), (0.35, 0.5, 0.3)), resolution=0.03)

render = jax.jit(render_depth, static_argnames=("intrinsics", "max_range", "noise_coeff",
                                                "dropout"))
carve_jit = jax.jit(carve, static_argnames=("grid", "intrinsics", "margin"))
fit_jit = jax.jit(fit_table_plane, static_argnames=("hypotheses", "threshold"))


def yaw_matrix(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_pile(rng: np.random.Generator, n_boxes: int = 6, max_objects: int = 8):
    """Boxes resting on the table, half of them stacked on an earlier one (a pile).

    Returns the Scene and a list of (pos, rot, half_extents, covered) per box, where `covered`
    says another box rests on it.
    """
    boxes = []
    for i in range(n_boxes):
        e = rng.uniform([0.04, 0.04, 0.025], [0.08, 0.08, 0.06])
        rot = yaw_matrix(rng.uniform(0, np.pi))
        if boxes and rng.uniform() < 0.5:
            j = int(rng.integers(len(boxes)))
            below = boxes[j]
            xy = below[0][:2] + rng.uniform(-0.02, 0.02, 2)
            z = below[0][2] + below[2][2] + e[2]
            below[3] = True
        else:
            xy, z = rng.uniform([-0.2, -0.3], [0.2, 0.3]), e[2]
        boxes.append([np.array([xy[0], xy[1], z]), rot, e, False])
    n = max_objects
    geom_type = np.full(n, 6, np.int32)
    size = np.ones((n, 3), np.float32) * 0.01
    pos = np.zeros((n, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
    active = np.zeros(n, bool)
    for i, (p, r, e, _) in enumerate(boxes):
        size[i], pos[i], rot[i], active[i] = e, p, r, True
    scene = Scene(geom_type=jnp.asarray(geom_type), size=jnp.asarray(size), pos=jnp.asarray(pos),
                  rot=jnp.asarray(rot), active=jnp.asarray(active),
                  table_active=jnp.array(True), table_half=jnp.zeros(2))
    return scene, boxes


def random_views(rng, n_views):
    """Camera poses 0.4-0.6 m above the table looking at points of the workspace."""
    poses = []
    for _ in range(n_views):
        pos = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4), rng.uniform(0.4, 0.6)])
        target = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.2, 0.2), 0.0])
        poses.append((jnp.asarray(pos, jnp.float32),
                      jnp.asarray(look_at(pos, target), jnp.float32)))
    return poses


def pixel_footprint(intr: Intrinsics, max_depth: float) -> float:
    """Lateral distance from a point to its pixel's centre ray: half a pixel diagonal at depth."""
    return 0.5 * math.hypot(1 / intr.fx, 1 / intr.fy) * max_depth


def voxel_index(grid: VoxelGrid, p: np.ndarray) -> int:
    ijk = np.floor((p - np.array(grid.bounds[0])) / grid.resolution).astype(int)
    nx, ny, nz = grid.shape
    return int((ijk[0] * ny + ijk[1]) * nz + ijk[2])


def carve_views(scene, views, grid=GRID, key=None, noise_coeff=0.0):
    possible = empty_grid(grid)
    history = [possible]
    for i, (pos, rot) in enumerate(views):
        depth = render(scene, pos, rot, intrinsics=INTR)
        if key is not None:
            depth = add_depth_noise(jax.random.fold_in(key, i), depth, noise_coeff, 0.05)
        points, valid = deproject(depth, INTR, pos, rot)
        plane, _ = fit_jit(jax.random.fold_in(jax.random.key(7), i), points, valid)
        possible = carve_jit(grid, possible, depth, INTR, pos, rot, plane)
        history.append(possible)
    return history


# --- table plane -----------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_fit_table_plane_finds_tilted_plane_under_40_percent_clutter(seed):
    rng = np.random.default_rng(seed)
    n_pts = 2560
    normal = rng.normal(size=3) * [0.15, 0.15, 0.0] + [0, 0, 1]
    normal /= np.linalg.norm(normal)
    assert np.degrees(np.arccos(normal[2])) < MAX_TILT_DEG  # 2-26° for seeds 0-3
    offset = rng.uniform(-0.05, 0.05)
    # 60% on the plane with 3 mm noise, 40% clutter: boxes' tops and loose points above
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    n_table = int(0.6 * n_pts)
    ab = rng.uniform(-0.4, 0.4, (n_table, 2))
    table = -offset * normal + ab[:, :1] * u + ab[:, 1:] * w
    table += rng.normal(0, 0.003, (n_table, 1)) * normal
    n_clutter = n_pts - n_table
    tops = rng.uniform([-0.2, -0.2, 0.05], [0.2, 0.2, 0.25], (n_clutter // 2, 3))
    tops[:, 2] = np.round(tops[:, 2] * 20) / 20  # a few horizontal tops at 5 cm steps
    loose = rng.uniform([-0.3, -0.3, 0.02], [0.3, 0.3, 0.3], (n_clutter - n_clutter // 2, 3))
    points = np.concatenate([table, tops, loose]).astype(np.float32)
    valid = rng.uniform(size=n_pts) < 0.95
    plane, ok = fit_jit(jax.random.key(seed), jnp.asarray(points), jnp.asarray(valid))
    plane = np.asarray(plane, np.float64)
    assert bool(ok)
    assert np.degrees(np.arccos(min(1.0, plane[:3] @ normal))) < 1.0
    assert abs(plane[3] - offset) < 0.003


def test_fit_table_plane_on_a_rendered_noisy_pile():
    rng = np.random.default_rng(11)
    scene, _ = random_pile(rng, n_boxes=7)
    pos = jnp.array([0.0, 0.0, 0.5])
    depth = render(scene, pos, top_down_rotation(0.4), intrinsics=INTR)
    depth = add_depth_noise(jax.random.key(0), depth, 0.01, 0.05)
    points, valid = deproject(depth, INTR, pos, top_down_rotation(0.4))
    plane, ok = fit_jit(jax.random.key(1), points, valid)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(plane), TABLE_PRIOR, atol=3e-3)


@pytest.mark.parametrize("seed,top_share", [(0, 0.7), (1, 0.8), (2, 0.9)])
def test_fit_table_plane_never_takes_a_top_that_fills_the_view_for_the_table(seed, top_share):
    """Most points on one box's top 27.5 cm up, the rest on the table around it: the top is
    the largest plane, but the table lies under it, so the fit is the table (z = 0); scored by
    inliers alone (below_weight 0, the paper's "largest plane") it is the top."""
    rng = np.random.default_rng(seed)
    n, n_top = 2000, int(top_share * 2000)
    top = np.c_[rng.uniform(-0.1, 0.1, (n_top, 2)), np.full(n_top, 0.275)]
    table = np.c_[rng.uniform(-0.2, 0.2, (n - n_top, 2)), np.zeros(n - n_top)]
    points = jnp.asarray(np.concatenate([top, table]) + rng.normal(0, 0.002, (n, 3)),
                         jnp.float32)
    plane, ok = fit_jit(jax.random.key(seed), points, jnp.ones(n, bool))
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(plane), TABLE_PRIOR, atol=3e-3)
    plane, _ = fit_jit(jax.random.key(seed), points, jnp.ones(n, bool), below_weight=0.0)
    assert abs(float(plane[3]) + 0.275) < 3e-3


def test_fit_table_plane_batched_equals_plain_on_close_views_of_piles():
    """The fitted plane decides which voxels are carved, so `vmap` (as training and the vector
    environments run it) and one view at a time give the same plane to 1e-6 on close views of
    tall piles."""
    rng = np.random.default_rng(5)
    depths, poses = [], []
    for i in range(12):
        scene, _ = random_pile(rng, n_boxes=int(rng.integers(2, 8)))
        pos = jnp.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 0.6)])
        rot = top_down_rotation(float(rng.uniform(0, 2 * np.pi)))
        depths.append(add_depth_noise(jax.random.key(i), render(scene, pos, rot,
                                                                intrinsics=INTR), 0.01, 0.05))
        poses.append((pos, rot))
    pos, rot = jnp.stack([p for p, _ in poses]), jnp.stack([r for _, r in poses])
    pts, val = jax.vmap(deproject, in_axes=(0, None, 0, 0))(jnp.stack(depths), INTR, pos, rot)
    keys = jax.random.split(jax.random.key(3), len(depths))
    planes, oks = jax.jit(jax.vmap(fit_table_plane))(keys, pts, val)
    for i in range(len(depths)):
        plane, ok = fit_jit(keys[i], pts[i], val[i])
        np.testing.assert_allclose(np.asarray(planes[i]), np.asarray(plane), atol=1e-6)
        np.testing.assert_allclose(np.asarray(plane), TABLE_PRIOR, atol=3e-3)
        assert bool(oks[i]) and bool(ok)


def test_fit_table_plane_without_valid_points_is_flagged_and_finite():
    for valid in (jnp.zeros(100, bool), jnp.arange(100) < 2):
        plane, ok = fit_jit(jax.random.key(0), jnp.zeros((100, 3)), valid)
        assert not bool(ok)
        np.testing.assert_array_equal(np.asarray(plane), TABLE_PRIOR)
    # collinear points span no plane
    line = jnp.stack([jnp.linspace(0, 1, 50), jnp.zeros(50), jnp.zeros(50)], -1)
    plane, ok = fit_jit(jax.random.key(0), line, jnp.ones(50, bool))
    assert not bool(ok) and np.all(np.isfinite(np.asarray(plane)))


# --- carving ---------------------------------------------------------------------------------

@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_views=st.integers(1, 4))
@example(seed=1501, n_views=1)  # a close view whose largest plane is a box's top (below-weight)
@example(seed=1459174190, n_views=4)  # the same, before session 15
def test_carve_never_removes_a_tag_inside_an_object_even_under_a_pile(seed, n_views):
    """A tag inside a box, deeper than half a voxel diagonal plus a pixel footprint, survives.

    Then the voxel centre is inside the box and so is the point of its pixel's ray at the same
    depth; that ray met the box first, so the voxel is not in front of the observed surface.
    """
    rng = np.random.default_rng(seed)
    scene, boxes = random_pile(rng)
    views = random_views(rng, n_views)
    possible = carve_views(scene, views, key=jax.random.key(seed), noise_coeff=0.003)[-1]
    shrink = 0.5 * math.sqrt(3) * GRID.resolution + pixel_footprint(INTR, 1.0)
    order = sorted(range(len(boxes)), key=lambda i: not boxes[i][3])  # covered boxes first
    for i in order:
        p, r, e, _ = boxes[i]
        if np.any(e <= shrink):
            continue
        local = rng.uniform(-(e - shrink), e - shrink)
        tag = p + r @ local
        assert bool(possible[voxel_index(GRID, tag)]), f"tag in box {i} carved"


@pytest.mark.parametrize("height,yaw", [(0.5, 0.0), (0.45, 0.7)])
def test_carve_frees_the_empty_space_a_top_down_camera_sees(height, yaw):
    """Empty table seen from straight above: z_obs = height on every pixel, so a voxel in view
    is free exactly when its centre is more than the margin above the table."""
    scene, _ = random_pile(np.random.default_rng(0), n_boxes=0)
    pos, rot = jnp.array([0.02, -0.05, height]), top_down_rotation(yaw)
    depth = render(scene, pos, rot, intrinsics=INTR)
    possible = carve_jit(GRID, empty_grid(GRID), depth, INTR, pos, rot, jnp.array(TABLE_PRIOR))
    c = GRID.centres().astype(np.float64)
    local = (c - np.asarray(pos, np.float64)) @ np.asarray(rot, np.float64)
    u = INTR.fx * local[:, 0] / local[:, 2] + INTR.cx
    v = INTR.fy * local[:, 1] / local[:, 2] + INTR.cy
    inner = (u > 0.5) & (u < INTR.width - 1.5) & (v > 0.5) & (v < INTR.height - 1.5)
    outer = (u < -1) | (u > INTR.width) | (v < -1) | (v > INTR.height)
    margin = carve_margin(GRID)
    possible = np.asarray(possible)
    assert np.all(~possible[inner & (c[:, 2] > margin)])   # seen empty space is carved
    assert np.all(possible[inner & (c[:, 2] < margin)])    # the layer on the table stays
    assert np.all(possible[outer])                         # outside the view stays possible
    assert np.sum(inner & (c[:, 2] > margin)) > 100


def test_possible_volume_never_grows_and_unseen_space_stays():
    rng = np.random.default_rng(3)
    scene, _ = random_pile(rng)
    history = carve_views(scene, random_views(rng, 4))
    for before, after in zip(history, history[1:]):
        assert not np.any(np.asarray(after) & ~np.asarray(before))
    assert np.sum(np.asarray(history[1])) > np.sum(np.asarray(history[-1]))


def test_carve_below_the_plane_and_on_empty_depth():
    possible = empty_grid(GRID)
    pos, rot = jnp.array([0.0, 0.0, 0.5]), top_down_rotation()
    zero = carve_jit(GRID, possible, jnp.zeros((INTR.height, INTR.width)), INTR, pos, rot,
                     jnp.array(TABLE_PRIOR))
    assert np.all(np.asarray(zero))  # no returns, table at z = 0: nothing is carved
    raised = jnp.array([0.0, 0.0, 1.0, -0.1])  # a table at z = 0.1
    kept = np.asarray(carve_jit(GRID, possible, jnp.zeros((INTR.height, INTR.width)), INTR,
                                pos, rot, raised))
    z = GRID.centres()[:, 2]
    h = GRID.resolution
    np.testing.assert_array_equal(kept, z > 0.1 - h / 2)


def test_voxel_grid_from_config_shape():
    grid = voxel_grid_from_config(WorkspaceConfig(), FusionConfig())
    assert grid.shape == (70, 100, 30) and grid.num_voxels == 210_000
    c = grid.centres()
    np.testing.assert_allclose(c[0], [-0.345, -0.495, 0.005], atol=1e-6)
    np.testing.assert_allclose(c[-1], [0.345, 0.495, 0.295], atol=1e-6)


def test_carve_jit_vmap_agree_and_trace_once():
    rng = np.random.default_rng(4)
    scene, _ = random_pile(rng)
    views = random_views(rng, 3)
    depths = jnp.stack([render(scene, p, r, intrinsics=INTR) for p, r in views])
    pos = jnp.stack([p for p, _ in views])
    rot = jnp.stack([r for _, r in views])
    plane = jnp.array(TABLE_PRIOR)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch(depths, pos, rot):
        return jax.vmap(carve, in_axes=(None, None, 0, None, 0, 0, None))(
            GRID, empty_grid(GRID), depths, INTR, pos, rot, plane)

    plain = [np.asarray(carve(GRID, empty_grid(GRID), d, INTR, p, r, plane))
             for d, p, r in zip(depths, pos, rot)]
    np.testing.assert_array_equal(np.asarray(batch(depths, pos, rot)), np.stack(plain))
    batch(depths, pos + 0.01, rot)
    fit_batch = jax.jit(jax.vmap(fit_table_plane, in_axes=(0, 0, 0)))
    pts, val = jax.vmap(deproject, in_axes=(0, None, 0, 0))(depths, INTR, pos, rot)
    keys = jax.random.split(jax.random.key(0), 3)
    planes, oks = fit_batch(keys, pts, val)
    for i in range(3):
        p_i, ok_i = fit_table_plane(keys[i], pts[i], val[i])
        np.testing.assert_allclose(np.asarray(planes[i]), np.asarray(p_i), atol=1e-5)
        assert bool(oks[i]) == bool(ok_i)


@pytest.mark.parametrize("density", [0.0, 0.001, 0.05, 1.0])
def test_masked_box_matches_the_centres_of_the_masked_voxels(density):
    """Mean, lowest and highest centre of the masked voxels from the grid's per-axis counts
    against float64 reductions over the centres themselves; empty: zeros, flagged."""
    rng = np.random.default_rng(int(density * 1000))
    mask = rng.uniform(size=GRID.num_voxels) < density
    mean, lo, hi, ok = jax.jit(masked_box, static_argnums=0)(GRID, jnp.asarray(mask))
    centres = GRID.centres().astype(np.float64)
    np.testing.assert_allclose(np.asarray(jax.jit(voxel_centres, static_argnums=0)(GRID)),
                               centres, atol=1e-6)
    assert bool(ok) == mask.any()
    if mask.any():
        np.testing.assert_allclose(np.asarray(mean), centres[mask].mean(0), atol=1e-5)
        np.testing.assert_allclose(np.asarray(lo), centres[mask].min(0), atol=1e-6)
        np.testing.assert_allclose(np.asarray(hi), centres[mask].max(0), atol=1e-6)
    else:
        assert not np.any(np.asarray(mean)) and not np.any(np.asarray(hi))
