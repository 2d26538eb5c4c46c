"""The planner never returns a grasp across an item wider than the gripper's reach: it closes
across the item's narrow side instead, takes another peak, or returns none. Checked against
`envs.retrieval.held_object` (vertical ray casts of the primitives) and a float64 chord. And
GG-CNN's training never draws crops from the validation banks' scenes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.grasping.planner import (
    fits,
    grasp_at_pixel,
    grasp_camera_pose,
    grasp_intrinsics,
    grasp_reach,
    image_angle,
    plan_grasp,
    project_to_pixels,
    refine_grasp,
)
from envs.retrieval import NO_ITEM, held_object
from rfusion_jax.camera import render_depth
from rfusion_jax.config import ConfigError, config_from_dict
from rfusion_jax.types import GEOM_BOX, Scene

CFG = config_from_dict({})
INTR = grasp_intrinsics(CFG)
SAMPLES, COMPLIANCE = CFG.retrieval.closing_samples, CFG.retrieval.grip_compliance
WIDE = (0.08, 0.10, 0.015)        # 16 x 20 cm: wider than the 14.5 cm reach every way
PAPERBACK = (0.10, 0.07, 0.015)   # 20 x 14 cm (envs/scenes/library.py)
BLOCK = (0.02, 0.02, 0.02)        # a 4 cm toy block


def _yaw(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], np.float32)


def _scene(size, yaw, block_on=False):
    """A flat box centred at the origin and a 4 cm block on it 4.5 cm out (inactive unless
    `block_on`): two slots either way, so every case compiles once."""
    pos = np.array([[0.0, 0.0, size[2]], [0.0, 0.045, 2 * size[2] + BLOCK[2]]], np.float32)
    return Scene(geom_type=jnp.full(2, GEOM_BOX, jnp.int32),
                 size=jnp.asarray([size, BLOCK], jnp.float32), pos=jnp.asarray(pos),
                 rot=jnp.asarray(np.stack([_yaw(yaw), _yaw(0.0)])),
                 active=jnp.asarray([True, block_on]), table_active=jnp.asarray(True),
                 table_half=jnp.zeros(2, jnp.float32))


def _chord64(size, yaw, centre, closing_yaw):
    """float64 reference: the box's chord (m) along the closing line through `centre`."""
    d = np.array([math.cos(closing_yaw), math.sin(closing_yaw)])
    s = np.linspace(-0.3, 0.3, 60001)
    local = (np.asarray(centre[:2], np.float64) + s[:, None] * d) @ _yaw(yaw)[:2, :2]
    inside = np.all(np.abs(local) <= np.asarray(size[:2]), axis=1)
    return float(s[inside].max() - s[inside].min()) if inside.any() else 0.0


@jax.jit
def _refined(scene, surface, closing_yaw):
    """GG-CNN's full-width grasp at the pixel that sees `surface`, closing along world
    `closing_yaw`, and that grasp refined, in the grasping view above the origin."""
    estimate = jnp.array([0.0, 0.0, 0.03])
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(scene, cam_pos, cam_rot, INTR)
    (index,), _ = project_to_pixels(INTR, cam_pos, cam_rot, surface[None])
    theta = image_angle(cam_rot, jnp.stack([jnp.cos(closing_yaw), jnp.sin(closing_yaw), 0.0]))
    maps = {"quality": jnp.ones(depth.shape), "angle": jnp.full(depth.shape, theta),
            "width": jnp.full(depth.shape, 2.0)}
    grasp = grasp_at_pixel(CFG, INTR, maps, index, jnp.asarray(True), depth, cam_pos, cam_rot,
                           estimate)
    return grasp, refine_grasp(CFG, INTR, grasp, index, depth, cam_pos, cam_rot)


def test_fits_is_the_reach_less_the_clearance():
    reach, c = grasp_reach(CFG), CFG.grasp.clearance
    assert reach == pytest.approx(0.145) and c == pytest.approx(0.003)
    assert bool(fits(0.140, reach, c)) and not bool(fits(0.143, reach, c))
    assert not bool(fits(0.16, reach, 0.0))


@pytest.mark.parametrize("yaw,closing", [(0.3, 0.3), (0.3, 1.9), (2.0, 2.6)])
def test_no_grasp_is_returned_across_an_item_wider_than_the_reach(yaw, closing):
    """Every line through the box's middle crosses at least 16 cm of it: the grasp along
    GG-CNN's line (held_object: not held) comes back invalid, and the refinement found no
    other."""
    scene = _scene(WIDE, yaw)
    surface = jnp.array([0.005, -0.01, 2 * WIDE[2]])
    before, after = _refined(scene, surface, jnp.float32(closing))
    assert bool(before.valid) and not bool(after.valid)
    assert _chord64(WIDE, yaw, np.asarray(before.centre), float(before.yaw)) > grasp_reach(CFG)
    assert int(held_object(scene, before, SAMPLES, COMPLIANCE)) == NO_ITEM
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(after))


@pytest.mark.parametrize("yaw,err", [(0.4, math.radians(85)), (2.2, math.radians(-80))])
def test_a_paperback_seen_along_its_length_is_grasped_across_its_narrow_side(yaw, err):
    """GG-CNN closing along the paperback's 20 cm side (too wide to hold): the planner turns
    the grasp across its 14 cm side, where the gripper holds it."""
    scene = _scene(PAPERBACK, yaw)
    across = yaw + math.pi / 2                   # the box's local y (7 cm half side)
    surface = jnp.array([0.01, 0.005, 2 * PAPERBACK[2]])
    before, after = _refined(scene, surface, jnp.float32(across + err))
    assert _chord64(PAPERBACK, yaw, np.asarray(before.centre), float(before.yaw)) > \
        grasp_reach(CFG)
    assert bool(after.valid)
    d = (float(after.yaw) - across) % math.pi
    assert min(d, math.pi - d) < math.radians(5)
    chord = _chord64(PAPERBACK, yaw, np.asarray(after.centre), float(after.yaw))
    assert fits(chord, float(after.width) + COMPLIANCE, 0.0)
    assert int(held_object(scene, after, SAMPLES, COMPLIANCE)) == 0


class _Maps:
    """A stand-in network whose 'parameters' are the four raw maps it returns."""

    def apply(self, params, depth):
        return {k: v[None] for k, v in params.items()}


def _peaks_at(cam_pos, cam_rot, points, heights):
    """Quality maps with a sharp bump of each height at each world point (K, 3)."""
    index, _ = project_to_pixels(INTR, cam_pos, cam_rot, jnp.asarray(points, jnp.float32))
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    bump = lambda k, h: h * np.exp(-((u - k % INTR.width) ** 2 +  # noqa: E731
                                     (v - k // INTR.width) ** 2) / 8.0)
    q = sum(bump(int(k), h) for k, h in zip(index, heights))
    return {"quality": jnp.asarray(q, jnp.float32), "cos": jnp.ones(q.shape, jnp.float32),
            "sin": jnp.zeros(q.shape, jnp.float32), "width": jnp.full(q.shape, 2.0, jnp.float32)}


def _two_peaks(cam_pos, cam_rot, first, second):
    """Quality maps with a high peak at world point `first` and a lower one at `second`."""
    return _peaks_at(cam_pos, cam_rot, jnp.stack([first, second]), (0.9, 0.6))


@jax.jit
def _plan(scene, maps, estimate):
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(scene, cam_pos, cam_rot, INTR)
    return plan_grasp(_Maps(), maps, CFG, depth, cam_pos, cam_rot, estimate)


@pytest.mark.parametrize("block_on", [False, True])
def test_the_planner_takes_another_peak_or_none_after_one_too_wide_to_hold(block_on):
    """The best peak lies on the 16 x 20 cm box: with a block on the box inside the mask the
    planner grasps the block (the next peak); with none it returns no valid grasp."""
    scene = _scene(WIDE, 0.3, block_on)
    estimate = jnp.array([0.0, 0.0, 0.03])
    maps = _two_peaks(*grasp_camera_pose(CFG, estimate), jnp.array([0.0, 0.0, 0.03]),
                      scene.pos[1] + jnp.array([0.0, 0.0, BLOCK[2]]))
    g = _plan(scene, maps, estimate)
    if block_on:
        assert bool(g.valid) and int(held_object(scene, g, SAMPLES, COMPLIANCE)) == 1
        np.testing.assert_allclose(np.asarray(g.centre[:2]), np.asarray(scene.pos[1, :2]),
                                   atol=0.006)
    else:
        assert not bool(g.valid)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))


SLAB = (0.3, 0.3, 0.015)          # 60 x 60 cm: runs off the crop on every side


@pytest.mark.parametrize("block_on", [False, True])
def test_a_grasp_whose_hold_no_chord_verifies_is_never_returned(block_on):
    """GG-CNN's best peak lies on a slab wider than the crop: no closing line through it ends
    in the crop, so nothing shows that the fingertips clear it (issue 21: such grasps held
    nothing). The planner grasps the block resting on the slab, a lower peak, or returns none;
    it used to return GG-CNN's own grasp on the slab, which holds nothing."""
    scene = _scene(SLAB, 0.3, block_on)
    estimate = jnp.array([0.0, 0.0, 0.03])
    maps = _two_peaks(*grasp_camera_pose(CFG, estimate), jnp.array([0.01, -0.01, 0.03]),
                      scene.pos[1] + jnp.array([0.0, 0.0, BLOCK[2]]))
    g = _plan(scene, maps, estimate)
    if block_on:
        assert bool(g.valid) and int(held_object(scene, g, SAMPLES, COMPLIANCE)) == 1
    else:
        assert not bool(g.valid)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))


def test_the_planner_looks_past_every_unverified_peak_in_the_mask():
    """Five peaks on the slab, 3 cm apart, all better than the block's (issue 21, nlos_one_pile
    scene 4 of a 3-item list: the best peaks crowd onto a cover too wide to hold): the
    candidates tile the mask, so the block is still found; three (wide_replans 2) were not."""
    scene = _scene(SLAB, 0.3, True)
    estimate = jnp.array([0.0, 0.0, 0.03])
    slab = [[0.0, 0.0, 0.03], [-0.03, 0.0, 0.03], [0.03, 0.0, 0.03], [0.0, -0.03, 0.03],
            [-0.03, -0.03, 0.03]]
    block = np.asarray(scene.pos[1]) + [0.0, 0.0, BLOCK[2]]
    maps = _peaks_at(*grasp_camera_pose(CFG, estimate), [*slab, block],
                     (0.9, 0.85, 0.8, 0.75, 0.7, 0.5))
    g = _plan(scene, maps, estimate)
    assert CFG.grasp.wide_replans >= 5
    assert bool(g.valid) and int(held_object(scene, g, SAMPLES, COMPLIANCE)) == 1


LOW = config_from_dict({}, ["grasp.view_height=0.3"])
TISSUE_BOX = (0.12, 0.06, 0.05)   # 24 x 12 x 10 cm
_plan_low = jax.jit(lambda scene, maps, estimate: plan_grasp(
    _Maps(), maps, LOW, render_depth(scene, *grasp_camera_pose(LOW, estimate), INTR),
    *grasp_camera_pose(LOW, estimate), estimate))


def test_a_two_sided_grasp_is_taken_before_a_hedge():
    """A tissue box 20 cm under the camera runs off the crop past three sides; the planner
    could hedge across its seen side, betting on the side it cannot see (issue 21: such bets
    lost on the paperback, 14.0 cm across, nlos_two_piles scene 44), or close on both seen
    sides of the block beside it, a lower peak. It takes the block."""
    box = np.array([0.0, 0.035, TISSUE_BOX[2]])               # seen side at y = -2.5 cm
    block = np.array([0.0, -0.052, BLOCK[2]])                 # 0.7 cm beyond it, on the table
    scene = Scene(geom_type=jnp.full(2, GEOM_BOX, jnp.int32),
                  size=jnp.asarray([TISSUE_BOX, BLOCK], jnp.float32),
                  pos=jnp.asarray([box, block], jnp.float32),
                  rot=jnp.asarray(np.stack([_yaw(0.0), _yaw(0.0)])),
                  active=jnp.asarray([True, True]), table_active=jnp.asarray(True),
                  table_half=jnp.zeros(2, jnp.float32))
    estimate = jnp.zeros(3)
    maps = _peaks_at(*grasp_camera_pose(LOW, estimate), [[0.01, 0.0, 2 * TISSUE_BOX[2]],
                                                         block + [0.0, 0.0, BLOCK[2]]],
                     (0.9, 0.6))
    g = _plan_low(scene, maps, estimate)
    assert bool(g.valid) and int(held_object(scene, g, SAMPLES, COMPLIANCE)) == 1


def test_training_refuses_target_banks_that_hold_validation_scenes():
    from agents.grasping.train import training_crops
    bad = config_from_dict({}, ["grasp_train.target_banks=data/eval_nlos_*.npz"])
    with pytest.raises(ConfigError, match="grasp_train.target_banks.*nlos.*seed 0"):
        training_crops(bad)


@pytest.mark.parametrize("block_on", [False, True])
def test_a_grasp_under_an_item_resting_on_the_one_grasped_is_made_on_top_of_it(block_on):
    """GG-CNN's peak lies on the paperback, a 4 cm block resting on it 4.5 cm out along the
    line the planner closes (across the paperback's 14 cm side): the fingers would stop on the
    block, which never reaches down to the closing height, and lift nothing. The planner grasps
    the block instead (§5: remove what is on top); alone, the paperback is grasped itself."""
    scene = _scene(PAPERBACK, 0.0, block_on)
    estimate = jnp.array([0.0, 0.0, 0.03])
    maps = _two_peaks(*grasp_camera_pose(CFG, estimate), jnp.array([0.0, 0.0, 0.03]),
                      jnp.array([-0.04, -0.03, 0.03]))
    g = _plan(scene, maps, estimate)
    assert bool(g.valid)
    assert int(held_object(scene, g, SAMPLES, COMPLIANCE)) == (1 if block_on else 0)


_plan_no_climb = jax.jit(lambda scene, maps, estimate: plan_grasp(
    _Maps(), maps, NO_CLIMB, render_depth(scene, *grasp_camera_pose(NO_CLIMB, estimate), INTR),
    *grasp_camera_pose(NO_CLIMB, estimate), estimate))
NO_CLIMB = config_from_dict({"grasp": {"climbs": 0}})


def test_the_fingers_close_below_the_top_of_what_they_meet_first():
    """Without the climb, the grasp across the paperback passes under the block resting on it:
    closing grasp_depth below the block's top (the highest surface between the open
    fingertips) rather than the paperback's, the fingers hold the block."""
    scene = _scene(PAPERBACK, 0.0, True)
    estimate = jnp.array([0.0, 0.0, 0.03])
    maps = _two_peaks(*grasp_camera_pose(CFG, estimate), jnp.array([0.0, 0.0, 0.03]),
                      jnp.array([-0.04, -0.03, 0.03]))
    g = _plan_no_climb(scene, maps, estimate)
    block_top = float(scene.pos[1, 2]) + BLOCK[2]
    assert bool(g.valid)
    assert float(g.centre[2]) == pytest.approx(block_top - CFG.grasp.grasp_depth, abs=0.004)
    assert int(held_object(scene, g, SAMPLES, COMPLIANCE)) == 1
