"""Depth camera: MuJoCo's C ray caster is the ground truth of `render_depth`."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.scenes import scene_from_mujoco
from rfusion_jax.camera import deproject, look_at, pixel_rays, render_depth, top_down_rotation
from rfusion_jax.types import Intrinsics, Scene

W, H = 48, 32
# jitted once per static configuration: eager op-by-op dispatch of a vmapped render is slow
render = jax.jit(render_depth, static_argnames=("intrinsics", "max_range", "noise_coeff",
                                                "dropout"))
TYPES = ("sphere", "capsule", "ellipsoid", "cylinder", "box")


def random_mjcf(rng: np.random.Generator, n_objects: int, table_half=(0.45, 0.6)) -> str:
    """A random scene: a finite table plane at z = 0 and primitives of every type."""
    geoms = []
    for i in range(n_objects):
        kind = TYPES[i % len(TYPES)]
        size = {"sphere": rng.uniform(0.02, 0.06, 1),
                "capsule": [rng.uniform(0.015, 0.04), rng.uniform(0.02, 0.06)],
                "ellipsoid": rng.uniform(0.015, 0.07, 3),
                "cylinder": [rng.uniform(0.015, 0.05), rng.uniform(0.01, 0.06)],
                "box": rng.uniform(0.01, 0.07, 3)}[kind]
        pos = [rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4), rng.uniform(0.0, 0.15)]
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        geoms.append(f'<geom name="g{i}" type="{kind}" size="{" ".join(map(str, size))}" '
                     f'pos="{" ".join(map(str, pos))}" quat="{" ".join(map(str, quat))}"/>')
    # an off-table plane (a tilted wall, one-sided like every MuJoCo plane) exercises plane slots
    geoms.append('<geom name="wall" type="plane" size="0.3 0.2 0.01" pos="0 0.55 0.1" '
                 'euler="80 0 0"/>')
    body = "\n".join(geoms)
    return f"""<mujoco><worldbody>
      <geom name="table" type="plane" size="{table_half[0]} {table_half[1]} 0.01"/>
      {body}
    </worldbody></mujoco>"""


def mujoco_depth(model, data, cam_pos, cam_rot, intrinsics, max_range):
    """float64 z-depth from mujoco.mj_ray per pixel with the same rays (docs/architecture.md §5)."""
    rays = pixel_rays(intrinsics).astype(np.float64) @ np.asarray(cam_rot, np.float64).T
    geomid = np.zeros(1, np.int32)
    out = np.array([mujoco.mj_ray(model, data, np.asarray(cam_pos, np.float64), r, None, 1, -1,
                                  geomid) for r in rays])
    out = np.where((out >= 0) & (out <= max_range), out, 0.0)
    return out.reshape(intrinsics.height, intrinsics.width)


def random_camera(rng):
    pos = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4), rng.uniform(0.35, 0.7)])
    target = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3), 0.0])
    if rng.uniform() < 0.3:  # a grazing view that sees past the table's edge
        target = np.array([rng.uniform(-0.3, 0.3), 2.0, 0.1])
    return pos, np.asarray(look_at(pos, target, up=(0.0, 0.0, 1.0)))


@pytest.mark.parametrize("seed", range(6))
def test_render_depth_matches_mujoco_mj_ray(seed):
    rng = np.random.default_rng(seed)
    model = mujoco.MjModel.from_xml_string(random_mjcf(rng, n_objects=15))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = scene_from_mujoco(model, data, max_objects=20)
    intr = Intrinsics.d415(W, H)
    hits = []
    for _ in range(3):
        cam_pos, cam_rot = random_camera(rng)
        ours = np.asarray(render(scene, jnp.asarray(cam_pos, jnp.float32),
                                 jnp.asarray(cam_rot, jnp.float32), intrinsics=intr,
                                 max_range=5.0))
        ref = mujoco_depth(model, data, cam_pos, cam_rot, intr, 5.0)
        same_hit = (ours > 0) == (ref > 0)
        assert same_hit.mean() >= 0.999, f"hit/miss differ on {np.sum(~same_hit)} pixels"
        both = (ours > 0) & (ref > 0)
        close = np.abs(ours - ref) <= 1e-3
        assert np.mean(close | ~both) >= 0.999
        hits.append(ref > 0)
    hits = np.stack(hits)
    assert 0.02 < 1 - hits.mean() < 0.98  # the views hold both hits and misses


def test_every_primitive_type_is_hit_like_mujoco():
    """One object per type straight below the camera: the centre pixel sees its top."""
    rng = np.random.default_rng(0)
    for kind in TYPES:
        xml = f"""<mujoco><worldbody><geom type="plane" size="0 0 1"/>
          <geom type="{kind}" size="0.05 0.04 0.03" pos="0 0 0.1" euler="20 30 40"/>
          </worldbody></mujoco>"""
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        scene = scene_from_mujoco(model, data)
        intr = Intrinsics.d415(33, 21)
        cam_pos, cam_rot = np.array([0.01, -0.02, 0.5]), np.asarray(top_down_rotation(0.3))
        ours = np.asarray(render(scene, jnp.asarray(cam_pos, jnp.float32),
                                 jnp.asarray(cam_rot, jnp.float32), intrinsics=intr))
        ref = mujoco_depth(model, data, cam_pos, cam_rot, intr, 2.0)
        np.testing.assert_allclose(ours, ref, atol=1e-4, err_msg=kind)
        assert ref[10, 16] < 0.49, kind  # the object, not the table at 0.5
    del rng


def test_intrinsics_convention():
    intr = Intrinsics.d415(64, 40)
    assert (intr.cx, intr.cy) == (31.5, 19.5)
    # the outer edges of the outer pixels span 65° x 40°
    np.testing.assert_allclose(2 * np.degrees(np.arctan(32 / intr.fx)), 65.0, rtol=1e-6)
    np.testing.assert_allclose(2 * np.degrees(np.arctan(20 / intr.fy)), 40.0, rtol=1e-6)
    rays = pixel_rays(intr).reshape(40, 64, 3)
    assert rays[0, 0, 0] < 0 and rays[0, 0, 1] < 0          # top-left: x left, y up
    assert rays[0, 63, 0] > 0 and rays[39, 0, 1] > 0        # column u grows right, row v down
    np.testing.assert_allclose(rays[..., 2], 1.0)


def test_top_down_image_axes_follow_the_convention():
    """A box at world +x shows up on the right; one at world +y at the top (yaw 0)."""
    def one_box(p):
        return Scene(geom_type=jnp.array([6]), size=jnp.full((1, 3), 0.03),
                     pos=jnp.array([p]), rot=jnp.eye(3)[None], active=jnp.array([True]),
                     table_active=jnp.array(True), table_half=jnp.zeros(2))
    intr = Intrinsics.d415(64, 40)
    cam_pos, cam_rot = jnp.array([0.0, 0.0, 0.5]), top_down_rotation(0.0)
    right = render(one_box([0.15, 0.0, 0.03]), cam_pos, cam_rot, intrinsics=intr)
    top = render(one_box([0.0, 0.1, 0.03]), cam_pos, cam_rot, intrinsics=intr)
    v, u = np.unravel_index(np.argmin(np.where(right > 0, right, 9)), right.shape)
    assert u > 40 and 15 <= v <= 24
    v, u = np.unravel_index(np.argmin(np.where(top > 0, top, 9)), top.shape)
    assert v < 12 and 25 <= u <= 38
    np.testing.assert_allclose(np.min(right), 0.5 - 0.06, atol=1e-5)


def _flat_scene(n=4):
    return Scene(geom_type=jnp.full((n,), 6), size=jnp.full((n, 3), 0.02),
                 pos=jnp.zeros((n, 3)), rot=jnp.tile(jnp.eye(3), (n, 1, 1)),
                 active=jnp.zeros(n, bool), table_active=jnp.array(True),
                 table_half=jnp.zeros(2))


def test_max_range_and_misses_read_zero():
    intr = Intrinsics.d415(16, 10)
    scene = _flat_scene()
    up = jnp.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]).T  # looks straight up
    assert np.all(np.asarray(render(scene, jnp.array([0, 0, 0.5]), up, intrinsics=intr)) == 0)
    far = render(scene, jnp.array([0, 0, 3.0]), top_down_rotation(), intrinsics=intr, max_range=2.0)
    assert np.all(np.asarray(far) == 0)
    no_table = scene.replace(table_active=jnp.array(False))
    assert np.all(np.asarray(render(no_table, jnp.array([0, 0, 0.5]),
                                    top_down_rotation(), intrinsics=intr)) == 0)


def test_depth_noise_grows_with_depth_squared_and_dropout_rate():
    intr = Intrinsics.d415(160, 96)
    scene = _flat_scene()
    rot = top_down_rotation()
    coeff, drop = 0.01, 0.2
    stds = []
    for h in (0.5, 1.0):
        clean = render(scene, jnp.array([0, 0, h]), rot, intrinsics=intr)
        noisy = render(scene, jnp.array([0, 0, h]), rot, intrinsics=intr, key=jax.random.key(1),
                             noise_coeff=coeff, dropout=drop)
        kept = np.asarray(noisy) > 0
        assert abs(1 - kept.mean() - drop) < 0.02
        err = (np.asarray(noisy) - np.asarray(clean))[kept] / np.asarray(clean)[kept] ** 2
        stds.append(err.std())
        assert np.all(np.isfinite(np.asarray(noisy)))
    np.testing.assert_allclose(stds, coeff, rtol=0.1)


def test_deproject_matches_float64_reference():
    rng = np.random.default_rng(3)
    intr = Intrinsics(20, 12, 17.0, 15.5, 9.2, 6.1)
    depth = rng.uniform(0.2, 1.5, (12, 20)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    pos = rng.normal(size=3)
    points, valid = deproject(jnp.asarray(depth), intr, jnp.asarray(pos, jnp.float32),
                              jnp.asarray(rot, jnp.float32))
    ref = np.zeros((12, 20, 3))
    for v in range(12):
        for u in range(20):
            z = float(depth[v, u])
            ref[v, u] = pos + rot @ np.array([(u - 9.2) / 17.0 * z, (v - 6.1) / 15.5 * z, z])
    ref_valid = depth.reshape(-1) > 0
    np.testing.assert_array_equal(np.asarray(valid), ref_valid)
    np.testing.assert_allclose(np.asarray(points)[ref_valid], ref.reshape(-1, 3)[ref_valid],
                               atol=1e-5)
    assert np.all(np.asarray(points)[~ref_valid] == 0)


def test_deproject_of_render_lands_on_the_surface():
    intr = Intrinsics.d415(32, 20)
    scene = _flat_scene()
    pos, rot = jnp.array([0.05, -0.1, 0.6]), look_at([0.05, -0.1, 0.6], [0.1, 0.2, 0.0])
    points, valid = deproject(render(scene, pos, rot, intrinsics=intr), intr, pos, rot)
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(np.asarray(points)[:, 2], 0.0, atol=1e-5)
    zero_points, zero_valid = deproject(jnp.zeros((20, 32)), intr, pos, rot)
    assert not np.any(np.asarray(zero_valid)) and np.all(np.isfinite(np.asarray(zero_points)))


def test_jit_vmap_agree_and_trace_once():
    rng = np.random.default_rng(5)
    model = mujoco.MjModel.from_xml_string(random_mjcf(rng, n_objects=6))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = jax.tree.map(jnp.asarray, scene_from_mujoco(model, data, max_objects=8))
    intr = Intrinsics.d415(24, 16)
    poses = [random_camera(rng) for _ in range(3)]
    pos = jnp.asarray(np.stack([p for p, _ in poses]), jnp.float32)
    rot = jnp.asarray(np.stack([r for _, r in poses]), jnp.float32)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch(scene, pos, rot):
        return jax.vmap(render_depth, in_axes=(None, 0, 0, None))(scene, pos, rot, intr)

    plain = np.stack([np.asarray(render(scene, p, r, intrinsics=intr)) for p, r in zip(pos, rot)])
    for _ in range(2):
        np.testing.assert_allclose(np.asarray(batch(scene, pos, rot)), plain, atol=1e-5)
    batch(scene, pos + 0.01, rot)  # same shapes: no retrace


def test_scene_from_mujoco_rejects_unsupported_and_overflow():
    xml = """<mujoco><asset><hfield name="h" nrow="2" ncol="2" size="1 1 1 0.1"/></asset>
      <worldbody><geom name="terrain" type="hfield" hfield="h"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    with pytest.raises(ValueError, match="terrain.*HFIELD"):
        scene_from_mujoco(model, data)
    model = mujoco.MjModel.from_xml_string(random_mjcf(np.random.default_rng(0), 5))
    with pytest.raises(ValueError, match="max_objects"):
        scene_from_mujoco(model, mujoco.MjData(model), max_objects=3)


@pytest.mark.parametrize("seed", range(3))
def test_static_slot_types_render_like_types_read_at_run_time(seed):
    """The per-type path (static `slot_types`, each slot its own routine) and the run-time path
    (every routine, the slot's own selected) are the same function of the scene: the same
    hits and misses, depths equal to float32 rounding (their operations are ordered apart)."""
    rng = np.random.default_rng(100 + seed)
    model = mujoco.MjModel.from_xml_string(random_mjcf(rng, n_objects=12))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = scene_from_mujoco(model, data, max_objects=16)
    assert scene.slot_types == tuple(int(t) for t in scene.geom_type)
    intr = Intrinsics.d415(W, H)
    for _ in range(2):
        cam_pos, cam_rot = (jnp.asarray(x, jnp.float32) for x in random_camera(rng))
        typed = render(scene, cam_pos, cam_rot, intrinsics=intr, max_range=5.0)
        untyped = render(scene.replace(slot_types=None), cam_pos, cam_rot, intrinsics=intr,
                         max_range=5.0)
        np.testing.assert_array_equal(np.asarray(typed) == 0, np.asarray(untyped) == 0)
        np.testing.assert_allclose(np.asarray(typed), np.asarray(untyped), rtol=0, atol=1e-5)


def test_with_slot_types_needs_one_layout_for_the_whole_batch():
    from rfusion_jax.types import static_slot_types
    assert static_slot_types(np.array([[6, 3, 2], [6, 3, 2]])) == (6, 3, 2)
    assert static_slot_types(np.array([[6, 3, 2], [6, 2, 2]])) is None
    assert static_slot_types(np.array([5, 5])) == (5, 5)
