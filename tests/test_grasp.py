"""The grasp stage: labels from geometry against float64 ray casts of hand-placed primitives,
the rectangle metric against hand-computed IoUs, the RF attention mask against numpy, the
planner on synthetic maps (in-mask peak, pixel -> world through deproject, invalid inputs,
jit = no-jit = vmap), and the shipped weights on fixed validation crops."""

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from agents.grasping.ggcnn import SHIPPED, load_ggcnn
from agents.grasping.labels import (
    grasp_correct,
    grasp_labels,
    grasp_rectangle,
    polygon_iou,
    render_crops,
    render_with_slots,
)
from agents.grasping.planner import (
    attention_mask,
    attention_radius,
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
from envs.scenes import load_bank
from rfusion_jax.camera import deproject, render_depth
from rfusion_jax.config import config_from_dict, load_config
from rfusion_jax.types import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE, GraspPose, Scene

CFG = config_from_dict({})
INTR = grasp_intrinsics(CFG)
# GG-CNN's peaks unrefined: the table-wide slab under the synthetic peaks is wider than any
# grasp, so the refinement (on by default) verifies none and the planner returns none.
PEAKS = config_from_dict({}, ["grasp.refine=false"])
ROOT = Path(__file__).resolve().parents[1]


def _yaw(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _scene(objects):
    """A Scene of (geom_type, size, pos, rot) slots on the unbounded table."""
    t, size, pos, rot = zip(*objects)
    return Scene(geom_type=jnp.asarray(t, jnp.int32), size=jnp.asarray(size, jnp.float32),
                 pos=jnp.asarray(pos, jnp.float32), rot=jnp.asarray(np.stack(rot), jnp.float32),
                 active=jnp.ones(len(t), bool), table_active=jnp.asarray(True),
                 table_half=jnp.zeros(2, jnp.float32))


def _rays_world(cam_rot):
    """float64 world rays of every pixel (row-major), from the pinhole model of
    docs/architecture.md §2."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    d = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    return d.reshape(-1, 3) @ np.asarray(cam_rot, np.float64).T


@jax.jit
def _label_fn(scene, target):
    cam_pos, cam_rot = grasp_camera_pose(CFG, target)
    depth, slot = render_with_slots(scene, cam_pos, cam_rot, INTR, CFG.camera.max_range)
    maps, truth = grasp_labels(scene, depth, slot, INTR, cam_pos, cam_rot, CFG)
    return maps, truth, cam_pos, cam_rot


def _labels(scene, target):
    """Label maps, ground truth and the grasping view above `target` (one compile per size)."""
    maps, truth, cam_pos, cam_rot = _label_fn(scene, jnp.asarray(target, jnp.float32))
    return (jax.tree.map(np.asarray, maps), jax.tree.map(np.asarray, truth),
            np.asarray(cam_pos, np.float64), np.asarray(cam_rot, np.float64))


def _image_theta(cam_rot, world_dir):
    d = np.asarray(cam_rot).T @ np.asarray(world_dir, np.float64)
    return math.atan2(d[1], d[0])


def _check(maps, want, theta, opening_m, depth_z, any_angle=False):
    """Labels agree with the reference region `want` (up to pixels on its boundary)."""
    got = maps["quality"].reshape(-1) > 0
    assert want.sum() > 20
    assert (got ^ want).sum() <= 0.08 * want.sum()
    both = got & want
    if any_angle:
        assert np.all(maps["angle_weight"].reshape(-1)[both] == 0)
    else:
        np.testing.assert_allclose(maps["cos"].reshape(-1)[both], math.cos(2 * theta), atol=1e-4)
        np.testing.assert_allclose(maps["sin"].reshape(-1)[both], math.sin(2 * theta), atol=1e-4)
    width = opening_m * INTR.fx / depth_z[both] / CFG.grasp.max_width_px
    np.testing.assert_allclose(maps["width"].reshape(-1)[both], width, rtol=1e-4)


@pytest.mark.parametrize("yaw,size", [(0.0, (0.045, 0.03, 0.02)), (0.7, (0.045, 0.03, 0.02)),
                                      (2.1, (0.025, 0.05, 0.015))])
def test_box_labels_close_across_its_shorter_side(yaw, size):
    pos = np.array([0.01, -0.02, size[2]])
    maps, truth, cam_pos, cam_rot = _labels(_scene([(GEOM_BOX, size, pos, _yaw(yaw))]), pos)
    rays = _rays_world(cam_rot)
    t = (cam_pos[2] - 2 * size[2]) / -rays[:, 2]              # the top face z = 2 hz
    p = cam_pos + t[:, None] * rays
    local = (p - pos) @ _yaw(yaw)                              # box frame
    short, long_ = (0, 1) if size[0] <= size[1] else (1, 0)
    want = (np.abs(local[:, short]) <= size[short] / 3) & (np.abs(local[:, long_]) <= size[long_])
    closing = _yaw(yaw)[:, short]
    _check(maps, want, _image_theta(cam_rot, closing), 2 * size[short], t)
    assert truth["present"][0] and not truth["any_angle"][0]


@pytest.mark.parametrize("yaw", [0.3, 1.9])
def test_lying_capsule_labels_close_across_its_diameter(yaw):
    r, h = 0.03, 0.06
    lying = _yaw(yaw) @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])   # axis z -> world yaw
    pos = np.array([0.0, 0.01, r])
    maps, _, cam_pos, cam_rot = _labels(_scene([(GEOM_CAPSULE, (r, h, 0), pos, lying)]), pos)
    rays = _rays_world(cam_rot)
    axis = lying[:, 2]
    # Ray against the infinite cylinder |(p - pos) x axis| = r, nearest root.
    o, d = cam_pos - pos, rays
    op, dp = o - (o @ axis) * axis, d - (d @ axis)[:, None] * axis
    a, b, c = np.sum(dp * dp, 1), np.sum(dp * op, 1), op @ op - r * r
    t = (-b - np.sqrt(np.maximum(b * b - a * c, 0))) / a
    p = cam_pos + t[:, None] * rays - pos
    closing = np.cross([0, 0, 1.0], axis)
    want = (b * b - a * c > 0) & (np.abs(p @ closing) <= r / 3) & (np.abs(p @ axis) <= h)
    _check(maps, want, _image_theta(cam_rot, closing), 2 * r, t)


def test_sphere_and_standing_capsule_take_any_angle():
    r = 0.03
    for geom, size, pos, cap in [(GEOM_SPHERE, (r, 0, 0), np.array([0.02, 0.0, r]), 0.0),
                                 (GEOM_CAPSULE, (r, 0.02, 0), np.array([0.0, 0.0, 0.05]), 0.02)]:
        maps, truth, cam_pos, cam_rot = _labels(_scene([(geom, size, pos, np.eye(3))]), pos)
        rays = _rays_world(cam_rot)
        o = cam_pos - (pos + [0, 0, cap])             # the sphere (or top cap) seen from above
        a, b, c = np.sum(rays * rays, 1), rays @ o, o @ o - r * r
        t = (-b - np.sqrt(np.maximum(b * b - a * c, 0))) / a
        p = cam_pos + t[:, None] * rays
        want = (b * b - a * c > 0) & (np.hypot(p[:, 0] - pos[0], p[:, 1] - pos[1]) <= r / 3)
        _check(maps, want, 0.0, 2 * r, t, any_angle=True)
        assert truth["any_angle"][0]


def test_objects_wider_than_the_opening_or_tilted_boxes_get_no_grasp():
    assert grasp_reach(CFG) == pytest.approx(0.145)  # 85 mm stroke + 6 cm compliance
    wide = (GEOM_BOX, (0.12, 0.075, 0.05), np.array([0.0, 0.0, 0.05]), _yaw(0.4))  # 15 cm
    tilt = np.array([[1, 0, 0], [0, math.cos(0.7), -math.sin(0.7)],
                     [0, math.sin(0.7), math.cos(0.7)]])
    tilted = (GEOM_BOX, (0.04, 0.02, 0.02), np.array([0.0, 0.0, 0.04]), tilt)
    for obj in (wide, tilted):
        maps, truth, _, _ = _labels(_scene([obj]), obj[2])
        assert maps["quality"].sum() == 0 and not truth["present"].any()


def test_a_cover_wider_than_the_stroke_but_held_with_compliance_is_labelled():
    """A 12 cm tissue box exceeds the 85 mm stroke, but `held_object` holds it (6 cm grip
    compliance), so GG-CNN must learn to grasp it: NLOS targets lie under such covers."""
    tissue = (GEOM_BOX, (0.12, 0.06, 0.05), np.array([0.0, 0.0, 0.05]), _yaw(0.4))
    maps, truth, _, _ = _labels(_scene([tissue]), tissue[2])
    assert maps["quality"].sum() > 20 and truth["present"][0]
    across = GraspPose(centre=jnp.array([0.0, 0.0, 0.08]), yaw=jnp.float32(0.4 + math.pi / 2),
                       width=jnp.float32(CFG.grasp.stroke), quality=jnp.float32(1.0),
                       valid=jnp.asarray(True))
    samples, compliance = CFG.retrieval.closing_samples, CFG.retrieval.grip_compliance
    assert int(held_object(_scene([tissue]), across, samples, compliance)) == 0
    assert int(held_object(_scene([tissue]), across, samples, 0.0)) == NO_ITEM


def test_an_occluded_part_gets_no_label():
    low = (GEOM_BOX, (0.045, 0.02, 0.02), np.array([0.0, 0.0, 0.02]), np.eye(3))
    cover = (GEOM_BOX, (0.08, 0.08, 0.01), np.array([0.06, 0.0, 0.05]), np.eye(3))  # 16 cm
    alone, *_ = _labels(_scene([low]), low[2])
    covered, _, cam_pos, cam_rot = _labels(_scene([low, cover]), low[2])
    rays = _rays_world(cam_rot)
    t = (cam_pos[2] - 0.06) / -rays[:, 2]
    under = np.abs((cam_pos + t[:, None] * rays)[:, 0] - 0.06) <= 0.08     # below the cover
    q_alone, q_cov = alone["quality"].reshape(-1), covered["quality"].reshape(-1)
    assert q_alone[under].sum() > 20 and q_cov[under].sum() == 0
    assert np.array_equal(q_cov[~under] > 0, q_alone[~under] > 0)


def test_render_with_slots_is_render_depth():
    bank = load_bank(ROOT / "data" / "eval_los_one_pile.npz")
    task = bank.task(0)
    cam_pos, cam_rot = grasp_camera_pose(CFG, task.tag)
    depth, slot = jax.jit(lambda s: render_with_slots(s, cam_pos, cam_rot, INTR, 2.0))(task.scene)
    want = jax.jit(lambda s: render_depth(s, cam_pos, cam_rot, INTR))(task.scene)
    np.testing.assert_array_equal(np.asarray(depth) == 0, np.asarray(want) == 0)
    np.testing.assert_allclose(depth, want, rtol=0, atol=1e-5)  # float32 rounding apart
    assert (np.asarray(slot) >= 0).any() and (np.asarray(slot) == -1).any()


# --- The rectangle metric ----------------------------------------------------------------

@pytest.mark.parametrize("a,b,iou", [
    (((0, 0), 0.0, 2, 2), ((0, 0), 0.0, 2, 2), 1.0),
    (((0, 0), 0.0, 2, 2), ((1, 0), 0.0, 2, 2), 2 / 6),                   # half overlap
    (((0, 0), 0.0, 4, 2), ((0, 0), math.pi / 2, 4, 2), 4 / 12),          # crossed
    (((0, 0), 0.0, 2, 2), ((0, 0), math.pi / 4, 2, 2), math.sqrt(0.5)),  # octagon 8(√2-1)
    (((0, 0), 0.0, 2, 2), ((5, 0), 0.3, 2, 2), 0.0),
    (((0, 0), 0.0, 4, 4), ((0.5, 0.5), 0.0, 1, 1), 1 / 16),              # inside
])
def test_rectangle_iou_matches_hand_computed_cases(a, b, iou):
    assert polygon_iou(grasp_rectangle(*a), grasp_rectangle(*b)) == pytest.approx(iou, abs=1e-9)


def _truth(seg, angle, opening, any_angle=False):
    return {"present": np.array([True]), "seg": np.asarray([seg], np.float64),
            "angle": np.array([angle]), "opening_px": np.array([opening]),
            "any_angle": np.array([any_angle])}


def test_grasp_correct_applies_the_iou_and_angle_criterion():
    truth = _truth([[40, 50], [60, 50]], 1.2, 30.0)
    assert grasp_correct(47, 50, 1.2, 30.0, truth)                 # on the family's segment
    assert grasp_correct(50, 50, 1.2 + math.radians(25), 30.0, truth)
    assert grasp_correct(50, 50, 1.2 + math.pi, 30.0, truth)        # θ and θ + π: one grasp
    assert not grasp_correct(50, 50, 1.2 + math.radians(35), 30.0, truth)
    assert not grasp_correct(50, 80, 1.2, 30.0, truth)              # far off the object
    assert not grasp_correct(50, 50, 1.2, 3.0, truth)               # far too narrow: IoU 0.01
    assert grasp_correct(50, 50, -0.4, 30.0, _truth([[50, 50], [50, 50]], 0.0, 30.0, True))
    assert not grasp_correct(50, 50, 1.2, 30.0, {**truth, "present": np.array([False])})


# --- The attention mask and the planner --------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_attention_mask_matches_a_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    estimate = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3), rng.uniform(0, 0.1)])
    cam_pos, cam_rot = grasp_camera_pose(CFG, jnp.asarray(estimate, jnp.float32))
    depth = rng.uniform(0.2, 0.4, (INTR.height, INTR.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    radius = rng.uniform(0.02, 0.08)
    got = attention_mask(INTR, cam_pos, cam_rot, jnp.asarray(depth), jnp.asarray(estimate,
                         jnp.float32), radius)
    p = np.asarray(cam_pos, np.float64) + depth.reshape(-1, 1).astype(np.float64) * \
        _rays_world(cam_rot)
    dist = np.hypot(p[:, 0] - estimate[0], p[:, 1] - estimate[1])
    want = ((depth.reshape(-1) > 0) & (dist <= radius)).reshape(depth.shape)
    close = np.abs(dist - radius).reshape(depth.shape) < 1e-5     # float32 vs float64 ties
    assert np.array_equal(np.asarray(got)[~close], want[~close]) and want.sum() > 10


def test_attention_radius_adapts_to_the_target_size_only_when_asked():
    assert attention_radius(CFG, 0.3) == 0.05
    sized = config_from_dict({}, ["grasp.attention_from_size=true"])
    assert float(attention_radius(sized, 0.22)) == pytest.approx(0.11)
    assert float(attention_radius(sized, 0.04)) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="object_extent"):
        attention_radius(sized)


class _Maps:
    """A stand-in network whose 'parameters' are the four raw maps it returns."""

    def apply(self, params, depth):
        return {k: v[None] for k, v in params.items()}


def _synthetic(theta=0.4, width=0.5):
    """Two quality bumps: the higher one 10 cm from the estimate, the lower one 2 cm away."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    bump = lambda cu, cv, h: h * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / 8.0)  # noqa: E731
    q = bump(20, 30, 0.9) + bump(52, 44, 0.6)
    return {"quality": jnp.asarray(q, jnp.float32),
            "cos": jnp.full(q.shape, math.cos(2 * theta), jnp.float32),
            "sin": jnp.full(q.shape, math.sin(2 * theta), jnp.float32),
            "width": jnp.full(q.shape, width, jnp.float32)}


def _flat(height=0.05):
    """A table-top scene: a thick slab whose top is at `height`."""
    return _scene([(GEOM_BOX, (0.5, 0.5, height / 2), np.array([0.0, 0.0, height / 2]),
                    np.eye(3))])


def test_plan_grasp_takes_the_peak_inside_the_mask_and_maps_it_to_the_world():
    estimate = jnp.array([0.05, -0.04, 0.05])
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(_flat(), cam_pos, cam_rot, INTR)
    maps = _synthetic(theta=0.4, width=0.35)   # an opening within the stroke
    g = plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate)
    # Reference: scipy-smoothed quality, argmax inside a float64 5 cm circle.
    q = ndimage.gaussian_filter(np.asarray(maps["quality"], np.float64), CFG.grasp.sigma,
                                mode="nearest").reshape(-1)
    p = np.asarray(cam_pos, np.float64) + np.asarray(depth, np.float64).reshape(-1, 1) * \
        _rays_world(cam_rot)
    inside = np.hypot(p[:, 0] - 0.05, p[:, 1] + 0.04) <= 0.05
    k = int(np.argmax(np.where(inside, q, -np.inf)))
    assert bool(g.valid) and float(g.quality) == pytest.approx(q[k], abs=1e-5)
    points, _ = deproject(depth, INTR, cam_pos, cam_rot)
    np.testing.assert_allclose(g.centre[:2], points[k, :2], atol=1e-6)
    assert float(g.centre[2]) == pytest.approx(0.05 - 0.02, abs=1e-6)
    # Back through the pinhole: the grasp's surface point lands on the chosen pixel.
    cam = np.asarray(cam_rot, np.float64).T @ (np.asarray(g.centre, np.float64) + [0, 0, 0.02] -
                                               np.asarray(cam_pos, np.float64))
    u, v = INTR.fx * cam[0] / cam[2] + INTR.cx, INTR.fy * cam[1] / cam[2] + INTR.cy
    assert (round(v), round(u)) == divmod(k, INTR.width)
    # Image angle 0.4 (u right, v down) seen from above with image x = world x: yaw -0.4.
    d = (float(g.yaw) + 0.4) % math.pi
    assert min(d, math.pi - d) < 1e-5
    opening = 0.35 * CFG.grasp.max_width_px * float(depth.reshape(-1)[k]) / INTR.fx
    assert opening + CFG.grasp.width_margin < CFG.grasp.stroke
    assert float(g.width) == pytest.approx(opening + CFG.grasp.width_margin, rel=1e-5)


def test_plan_grasp_flags_invalid_inputs_without_nan():
    estimate = jnp.array([0.0, 0.0, 0.05])
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(_flat(), cam_pos, cam_rot, INTR)
    maps = _synthetic()
    cases = {"no depth": (jnp.zeros_like(depth), estimate),
             "NaN depth": (jnp.full_like(depth, jnp.nan), estimate),
             "estimate outside the view": (depth, jnp.array([0.3, 0.3, 0.05]))}
    for name, (d, e) in cases.items():
        g = plan_grasp(_Maps(), maps, CFG, d, cam_pos, cam_rot, e)
        assert not bool(g.valid), name
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g)), name
        assert float(g.width) == pytest.approx(CFG.grasp.stroke) and float(g.quality) == 0.0
    wide = plan_grasp(_Maps(), _synthetic(width=3.0), CFG, depth, cam_pos, cam_rot, estimate)
    assert float(wide.width) == pytest.approx(CFG.grasp.stroke)


def test_plan_grasp_jit_equals_no_jit_and_vmaps():
    network, params, _ = load_ggcnn(SHIPPED, CFG)
    bank = load_bank(ROOT / "data" / "eval_los_scattered.npz")
    tags = jnp.asarray(bank.tag_pos[np.arange(2), bank.target[:2]])
    views = jax.vmap(lambda e: grasp_camera_pose(CFG, e))(tags)
    tasks = bank.tasks(np.arange(2))
    depth = jax.jit(jax.vmap(lambda s, p, r: render_depth(s, p, r, INTR)))(tasks.scene, *views)
    plan = lambda d, p, r, e: plan_grasp(network, params, CFG, d, p, r, e)  # noqa: E731
    batched = jax.jit(jax.vmap(plan))(depth, *views, tags)
    assert bool(batched.valid.all())
    for i, run in ((0, plan), (1, jax.jit(plan))):
        one = run(depth[i], views[0][i], views[1][i], tags[i])
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], atol=1e-5)


def test_shipped_weights_find_correct_grasps_on_fixed_validation_crops():
    network, params, header = load_ggcnn(SHIPPED, CFG)
    from agents.grasping.train import predict
    tasks = []
    for name in ("eval_los_scattered", "eval_los_one_pile"):
        bank = load_bank(ROOT / "data" / f"{name}.npz")
        tasks.append(bank.tasks(np.arange(12)))
    tasks = jax.tree.map(lambda *x: jnp.concatenate(x), *tasks)
    crops = render_crops(jax.random.PRNGKey(0), tasks, CFG, augment=False, chunk=24)
    pred = predict(network, params, CFG, crops, chunk=24)
    ok = [grasp_correct(*p[:4], jax.tree.map(lambda x: x[i], crops.truth))
          for i, p in enumerate(pred["best"]) if crops.truth["present"][i].any()]
    assert len(ok) >= 15
    # the shipped weights: 23 of 24; the session-3 weights they replaced (trained at 0.24-0.375 m
    # for 2000 steps): 19 of 24, under this floor
    assert np.mean(ok) >= 0.85, f"{np.mean(ok):.2f} of {len(ok)} crops correct"


# --- Depth refinement of GG-CNN's grasp ---------------------------------------------------

@functools.partial(jax.jit, static_argnames="cfg")
def _refine_case(scene, estimate, surface, yaw, cfg=CFG):
    """Depth of the grasping view above `estimate`, GG-CNN's grasp at the pixel that sees
    `surface` with closing direction `yaw`, and that grasp refined."""
    cam_pos, cam_rot = grasp_camera_pose(cfg, estimate)
    depth = render_depth(scene, cam_pos, cam_rot, INTR)
    (index,), _ = project_to_pixels(INTR, cam_pos, cam_rot, surface[None])
    grasp = _gg_grasp(depth, index, yaw, cam_pos, cam_rot, estimate)
    return grasp, refine_grasp(cfg, INTR, grasp, index, depth, cam_pos, cam_rot), depth, index


_refine = jax.jit(lambda g, i, d, p, r: refine_grasp(CFG, INTR, g, i, d, p, r))


def _gg_grasp(depth, index, yaw, cam_pos, cam_rot, estimate):
    """`grasp_at_pixel` of constant maps whose angle closes along world `yaw`, at full width."""
    theta = image_angle(cam_rot, jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0]))
    maps = {"quality": jnp.ones(depth.shape), "angle": jnp.full(depth.shape, theta),
            "width": jnp.full(depth.shape, 2.0)}
    return grasp_at_pixel(CFG, INTR, maps, index, jnp.asarray(True), depth, cam_pos, cam_rot,
                          estimate)


def _fold(a):
    """|a| modulo π, in [0, π/2]: the angle between two closing lines."""
    a = abs(a) % math.pi
    return min(a, math.pi - a)


# (name, half sizes, the local axis to close across): the covers over NLOS targets.
COVERS = {"paperback": ((0.07, 0.10, 0.015), 0), "tissue_box": ((0.12, 0.06, 0.05), 1)}


@pytest.mark.parametrize("cover,yaw,off,err", [
    ("paperback", 0.3, 0.02, math.radians(20)), ("paperback", 2.2, -0.015, math.radians(-17)),
    ("paperback", 4.0, 0.02, math.radians(24)), ("tissue_box", 1.1, -0.02, math.radians(15)),
    ("tissue_box", 5.5, 0.02, math.radians(-22))])
def test_refinement_centres_a_cover_wider_than_the_stroke_so_it_is_held(cover, yaw, off, err):
    size, short = COVERS[cover]
    rot = _yaw(yaw)
    pos = np.array([0.03, -0.02, size[2]])
    scene = _scene([(GEOM_BOX, size, pos, rot)])
    across, along = rot[:, short], rot[:, 1 - short]
    # GG-CNN's pixel: a couple of cm off the centre line (and along it), its angle 15-25° off.
    surface = pos + off * across + 0.01 * along + [0, 0, size[2]]
    estimate = pos + [0.01, 0.01, size[2]]
    yaw0 = math.atan2(across[1], across[0]) + err
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    before, after, _, _ = _refine_case(scene, f(estimate), f(surface), f(yaw0))
    assert bool(after.valid)
    c = np.asarray(after.centre, np.float64)
    assert abs((c - pos) @ across) < 0.002                      # on the centre line
    assert float(after.centre[2]) == pytest.approx(float(before.centre[2]))
    assert _fold(float(after.yaw) - math.atan2(across[1], across[0])) < math.radians(3)
    assert float(after.width) == pytest.approx(CFG.grasp.stroke)
    samples, compliance = CFG.retrieval.closing_samples, CFG.retrieval.grip_compliance
    assert int(held_object(scene, after, samples, compliance)) == 0
    assert int(held_object(scene, before, samples, compliance)) == NO_ITEM


@pytest.mark.parametrize("yaw,err", [(0.4, math.radians(20)), (2.5, math.radians(-18))])
def test_refinement_hedges_across_the_seen_edge_of_a_cover_wider_than_the_view(yaw, err):
    """A tissue box 20 cm under the camera (a view 0.3 m above the tag) fills the crop (±7 cm
    there) past one long side: one fingertip just beyond the side seen, fully open, holds it;
    without the hedge the grasp stays GG-CNN's, which does not."""
    low = config_from_dict({}, ["grasp.view_height=0.3"])
    size, short = COVERS["tissue_box"]
    rot = _yaw(yaw)
    across = rot[:, short]
    estimate = np.array([0.0, 0.0, 0.0])                      # the tag under the box
    pos = estimate + 0.035 * across + [0, 0, size[2]]         # its far side 9.5 cm out
    scene = _scene([(GEOM_BOX, size, pos, rot)])
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    surface = estimate + 0.01 * rot[:, 1 - short] + [0, 0, 2 * size[2]]
    before, after, depth, index = _refine_case(scene, f(estimate), f(surface),
                                               f(math.atan2(across[1], across[0]) + err), low)
    samples, compliance = CFG.retrieval.closing_samples, CFG.retrieval.grip_compliance
    assert int(held_object(scene, after, samples, compliance)) == 0
    assert int(held_object(scene, before, samples, compliance)) == NO_ITEM
    assert _fold(float(after.yaw) - math.atan2(across[1], across[0])) < math.radians(5)
    assert float(after.width) == pytest.approx(CFG.grasp.stroke)
    plain = config_from_dict({}, ["grasp.refine_one_sided=false", "grasp.view_height=0.3"])
    cam_pos, cam_rot = grasp_camera_pose(low, f(estimate))
    kept = refine_grasp(plain, INTR, before, index, depth, cam_pos, cam_rot)
    assert not bool(kept.valid)
    for a, b in zip(jax.tree.leaves(before.replace(valid=kept.valid)), jax.tree.leaves(kept)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_refinement_narrows_the_opening_to_a_small_item():
    """A 4 cm block: the chord plus width_margin, centred on the block, closing across it."""
    pos = np.array([0.0, 0.0, 0.02])
    scene = _scene([(GEOM_BOX, (0.02, 0.02, 0.02), pos, _yaw(0.5))])
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    _, after, _, _ = _refine_case(scene, f(pos + [0, 0, 0.02]), f(pos + [0.005, 0, 0.04]),
                                  f(0.5 + math.radians(12)))
    # Lines through an off-centre point cross a square's adjacent sides: no strip to fit,
    # the shortest chord wins, within a pixel step of across. Across either pair of sides: a
    # square's two chords tie, and rounding picks one.
    quarter = min(_fold(float(after.yaw) - 0.5), _fold(float(after.yaw) - 0.5 - math.pi / 2))
    assert quarter < math.radians(10)
    np.testing.assert_allclose(after.centre[:2], pos[:2], atol=0.005)
    assert float(after.width) == pytest.approx(0.04 + CFG.grasp.width_margin, abs=0.005)
    assert int(held_object(scene, after, CFG.retrieval.closing_samples,
                           CFG.retrieval.grip_compliance)) == 0


def test_refinement_refuses_the_grasp_when_no_chord_is_bounded_and_never_nans():
    """A slab wider than the crop: every closing line runs off it, so no chord verifies that
    the gripper holds it; GG-CNN's grasp comes back unchanged but invalid."""
    estimate = jnp.array([0.0, 0.0, 0.05])
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    before, after, depth, index = _refine_case(_flat(), estimate, f([0.01, 0.0, 0.05]), f(0.3))
    assert bool(before.valid) and not bool(after.valid)
    for a, b in zip(jax.tree.leaves(before.replace(valid=after.valid)), jax.tree.leaves(after)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    for name, d in {"no depth": jnp.zeros_like(depth), "NaN depth": jnp.full_like(depth, jnp.nan),
                    "dropout": jnp.where(jnp.arange(depth.size).reshape(depth.shape) % 3 == 0,
                                         0.0, depth)}.items():
        g = _gg_grasp(d, index, f(0.3), cam_pos, cam_rot, estimate)
        r = _refine(g, index, d, cam_pos, cam_rot)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(r)), name
        assert not bool(r.valid), name


def test_refinement_jit_equals_no_jit_and_vmaps():
    size, short = COVERS["paperback"]
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    cases = []
    for yaw, off in ((0.4, 0.02), (1.3, -0.02), (2.0, 0.01)):
        pos = np.array([0.0, 0.01, size[2]])
        scene = _scene([(GEOM_BOX, size, pos, _yaw(yaw))])
        across = _yaw(yaw)[:, short]
        estimate = f(pos + [0, 0, size[2]])
        _, _, depth, index = _refine_case(scene, estimate, f(pos + off * across + [0, 0, 0.03]),
                                          f(yaw + 0.3))
        cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
        cases.append((_gg_grasp(depth, index, f(yaw + 0.3), cam_pos, cam_rot, estimate), index,
                      depth, cam_pos, cam_rot))
    run = lambda g, i, d, p, r: refine_grasp(CFG, INTR, g, i, d, p, r)  # noqa: E731
    batched = jax.jit(jax.vmap(run))(*jax.tree.map(lambda *x: jnp.stack(x), *cases))
    for i, fn in ((0, run), (1, _refine), (2, _refine)):
        for a, b in zip(jax.tree.leaves(fn(*cases[i])), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], atol=1e-5)


def test_plan_grasp_refines_only_when_configured():
    assert CFG.grasp.refine and load_config(ROOT / "configs" / "default.yaml").grasp.refine
    plain = config_from_dict({}, ["grasp.refine=false"])
    size, short = COVERS["tissue_box"]
    pos = np.array([0.0, 0.0, size[2]])
    scene = _scene([(GEOM_BOX, size, pos, _yaw(0.7))])
    estimate = jnp.asarray(pos + [0.02, 0.0, size[2]], jnp.float32)
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(scene, cam_pos, cam_rot, INTR)
    maps = _synthetic(theta=0.4, width=0.5)
    g_plain = plan_grasp(_Maps(), maps, plain, depth, cam_pos, cam_rot, estimate)
    g_ref = plan_grasp(_Maps(), maps, CFG, depth, cam_pos, cam_rot, estimate)
    assert bool(g_plain.valid) and bool(g_ref.valid)
    assert int(held_object(scene, g_ref, CFG.retrieval.closing_samples,
                           CFG.retrieval.grip_compliance)) == 0
    assert _fold(float(g_ref.yaw) - float(g_plain.yaw)) > 0.05


# --- Retries: grasping away from the places that just failed ----------------------------------

R_EX = CFG.grasp.retry_exclusion_radius


def _avoid(*centres, slots=3):
    """The `avoid` buffer of `slots` with the given centres first, the rest invalid."""
    c = np.zeros((slots, 3), np.float32)
    c[:len(centres)] = np.asarray(centres, np.float32).reshape(-1, 3)
    return jnp.asarray(c), jnp.arange(slots) < len(centres)


def _flat_view():
    estimate = jnp.array([0.05, -0.04, 0.05])
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    return render_depth(_flat(), cam_pos, cam_rot, INTR), cam_pos, cam_rot, estimate


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_no_valid_failed_grasp_plans_exactly_as_without_avoid():
    depth, cam_pos, cam_rot, estimate = _flat_view()
    maps = _synthetic()
    g = plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate)
    stale = (jnp.asarray(np.tile(np.asarray(g.centre), (3, 1))), jnp.zeros(3, bool))
    _same(plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate, avoid=stale), g)
    _same(plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate, avoid=_avoid()), g)


@pytest.mark.parametrize("failed", [1, 2, 3])
def test_a_retry_takes_the_peak_outside_the_failed_grasps(failed):
    """Against numpy: the smoothed quality's argmax inside the 5 cm mask and at least the
    exclusion radius (x-y) from each failed centre, the failures being the earlier retries."""
    depth, cam_pos, cam_rot, estimate = _flat_view()
    maps = _synthetic()
    q = ndimage.gaussian_filter(np.asarray(maps["quality"], np.float64), CFG.grasp.sigma,
                                mode="nearest").reshape(-1)
    p = np.asarray(cam_pos, np.float64) + np.asarray(depth, np.float64).reshape(-1, 1) * \
        _rays_world(cam_rot)
    ok = np.hypot(p[:, 0] - 0.05, p[:, 1] + 0.04) <= 0.05
    centres = []
    for _ in range(failed):
        g = plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate,
                       avoid=_avoid(*centres))
        centres.append(np.asarray(g.centre))
    g = plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate, avoid=_avoid(*centres))
    for c in centres:
        ok &= np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) >= R_EX
    best = np.max(np.where(ok, q, -np.inf))
    assert bool(g.valid) and float(g.quality) == pytest.approx(best, abs=1e-5)
    # The bumps are round: pixels on a ring about one tie, so any of the tied maxima will do.
    tied = np.flatnonzero(ok & (q >= best - 1e-5))
    assert np.min(np.hypot(*(p[tied, :2] - np.asarray(g.centre[:2])).T)) < 1e-5
    assert min(np.hypot(*(np.asarray(g.centre[:2]) - c[:2])) for c in centres) >= R_EX - 1e-6


def test_a_retry_with_the_whole_mask_excluded_repeats_the_grasp():
    depth, cam_pos, cam_rot, estimate = _flat_view()
    maps = _synthetic()
    g = plan_grasp(_Maps(), maps, PEAKS, depth, cam_pos, cam_rot, estimate)
    wide = config_from_dict({}, ["grasp.retry_exclusion_radius=0.2", "grasp.refine=false"])
    _same(plan_grasp(_Maps(), maps, wide, depth, cam_pos, cam_rot, estimate,
                     avoid=_avoid(np.asarray(estimate))), g)
    off = config_from_dict({}, ["grasp.retry_exclusion_radius=0.0", "grasp.refine=false"])
    _same(plan_grasp(_Maps(), maps, off, depth, cam_pos, cam_rot, estimate,
                     avoid=_avoid(np.asarray(g.centre))), g)


@pytest.mark.parametrize("yaw", [0.7, 2.0])
def test_a_refined_retry_never_returns_onto_a_failed_grasp(yaw):
    """A cover wider than the stroke: the refinement centres GG-CNN's pixel on the cover's
    chord; a retry's grasp still keeps the exclusion radius from the failed one."""
    size, _ = COVERS["tissue_box"]
    pos = np.array([0.0, 0.0, size[2]])
    scene = _scene([(GEOM_BOX, size, pos, _yaw(yaw))])
    estimate = jnp.asarray(pos + [0.02, 0.0, size[2]], jnp.float32)
    cam_pos, cam_rot = grasp_camera_pose(CFG, estimate)
    depth = render_depth(scene, cam_pos, cam_rot, INTR)
    maps = _synthetic(theta=0.4, width=0.5)
    first = plan_grasp(_Maps(), maps, CFG, depth, cam_pos, cam_rot, estimate)
    retry = plan_grasp(_Maps(), maps, CFG, depth, cam_pos, cam_rot, estimate,
                       avoid=_avoid(np.asarray(first.centre)))
    assert bool(first.valid) and bool(retry.valid)
    assert np.hypot(*(np.asarray(retry.centre[:2]) - np.asarray(first.centre[:2]))) >= R_EX


def test_plan_grasp_with_avoid_jit_equals_no_jit():
    network, params, _ = load_ggcnn(SHIPPED, CFG)
    bank = load_bank(ROOT / "data" / "eval_nlos_one_pile.npz")
    tag = jnp.asarray(bank.tag_pos[0, bank.target[0]])
    cam_pos, cam_rot = grasp_camera_pose(CFG, tag)
    depth = render_depth(bank.task(0).scene, cam_pos, cam_rot, INTR)
    plan = lambda d, p, r, e, a: plan_grasp(network, params, CFG, d, p, r, e,  # noqa: E731
                                            avoid=a)
    first = plan(depth, cam_pos, cam_rot, tag, _avoid())
    avoid = _avoid(np.asarray(first.centre))
    retry = plan(depth, cam_pos, cam_rot, tag, avoid)
    for a, b in zip(jax.tree.leaves(retry),
                    jax.tree.leaves(jax.jit(plan)(depth, cam_pos, cam_rot, tag, avoid))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    assert bool(first.valid) and bool(retry.valid)
    assert np.hypot(*(np.asarray(retry.centre[:2]) - np.asarray(first.centre[:2]))) >= R_EX
