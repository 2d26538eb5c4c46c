"""The retrieval loop (§5, §8.3, §9.3, §9.5): which item the fingers hold against MuJoCo's own
ray-geom routine, lift and re-settle, range verification, the abort and re-localization rules,
the efficiency metric, the vision-only baseline, figure numbers, and an end-to-end retrieval
with the shipped policy and GG-CNN on a shipped NLOS scene."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from agents.evaluation.retrieval import (
    by_category,
    efficiency_summary,
    picks_summary,
    run_retrieval_eval,
)
from agents.grasping.planner import grasp_intrinsics
from envs.retrieval import (
    NO_ITEM,
    RetrievalEnv,
    closing_line,
    episode_metrics,
    held_object,
    resettle,
    run_mechanical_search,
    run_retrieval,
    target_visible,
)
from envs.scenes import LIBRARY, build_model, load_bank, scene_from_mujoco
from envs.search import Task
from rfusion_jax.camera import deproject, top_down_rotation
from rfusion_jax.config import Config
from rfusion_jax.files import repo_relative
from rfusion_jax.rf import round_trip_distance
from rfusion_jax.types import (
    GEOM_CAPSULE,
    GraspPose,
    RangeReading,
    Scene,
)
from rfusion_jax.verify import any_hold_verified, hold_decided, hold_verified, target_moved

ROOT = Path(__file__).resolve().parents[1]
CFG = Config()
QUIET_RF = dataclasses.replace(CFG.rf, outlier_rate=0.0, delta=1e-4)  # near-exact readings
INTR = grasp_intrinsics(CFG)   # the grasp camera's crop
NAMES = {it.name: k for k, it in enumerate(LIBRARY)}
SLOTS = 8
HELD = jax.jit(held_object, static_argnums=(2, 3))   # one compile for every 8-slot scene


# --- Hand-built scenes and a geometric grasp planner ------------------------------------------

def yaw_rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_scene(objects, slots=SLOTS):
    """objects: (item name, (x, y, z), yaw); capsules lie on their side along the yaw."""
    geom_type = np.full(slots, 2, np.int32)
    size = np.full((slots, 3), 0.01, np.float32)
    pos = np.zeros((slots, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (slots, 1, 1))
    active = np.zeros(slots, bool)
    items = np.full(slots, -1, np.int32)
    for j, (name, p, a) in enumerate(objects):
        it = LIBRARY[NAMES[name]]
        r = yaw_rot(a)
        if it.geom_type == GEOM_CAPSULE:  # axis z turned onto the yaw direction
            r = r @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
        geom_type[j], size[j, :len(it.size)], pos[j], rot[j] = it.geom_type, it.size, p, r
        active[j], items[j] = True, NAMES[name]
    scene = Scene(geom_type=geom_type, size=size, pos=pos, rot=rot, active=active,
                  table_active=np.asarray(True), table_half=np.zeros(2, np.float32))
    return scene, items


def grasp(centre, yaw=0.0, width=0.085, valid=True):
    return GraspPose(centre=np.asarray(centre, np.float32), yaw=np.float32(yaw),
                     width=np.float32(width), quality=np.float32(1.0), valid=np.asarray(valid))


def depth_planner(radius=0.05, stroke=0.085):
    """A non-learned planner on the depth image: the highest surface within `radius` of the
    aim point; its top patch's centre, closing across the patch's minor axis. It ignores
    `avoid`: its grasp is a function of the scene alone."""
    def plan(depth, cam_pos, cam_rot, aim, avoid):
        pts, ok = (np.asarray(a) for a in deproject(jnp.asarray(depth), INTR,
                                                    jnp.asarray(cam_pos), jnp.asarray(cam_rot)))
        ok = ok & (pts[:, 2] > 0.002)
        near = ok & (np.linalg.norm(pts[:, :2] - np.asarray(aim)[:2], axis=1) <= radius)
        if not near.any():
            return grasp(aim, valid=False)
        top = pts[near][np.argmax(pts[near, 2])]
        patch = pts[ok & (np.linalg.norm(pts[:, :2] - top[:2], axis=1) <= 0.1)
                    & (pts[:, 2] >= top[2] - 0.01)]
        xy = patch[:, :2].mean(0)
        minor = np.linalg.eigh(np.cov((patch[:, :2] - xy).T))[1][:, 0]
        return grasp([xy[0], xy[1], top[2] - min(0.02, top[2] / 2)],
                     np.arctan2(minor[1], minor[0]), stroke)
    return plan


def view(aim):
    return (np.asarray(aim, np.float32) + np.array([0, 0, CFG.env.pregrasp_height], np.float32),
            np.asarray(top_down_rotation(0.0)))


def env_state(env, scene, items, target, estimate=None, tag=None):
    tag = np.asarray(scene.pos[target]) if tag is None else tag
    task = Task(scene=scene, tag=np.asarray(tag, np.float32),
                tag_axis=np.array([1.0, 0.0, 0.0], np.float32))
    return env.reset(task, items, target, tag if estimate is None else estimate)


# --- Which item is held: against MuJoCo's mju_rayGeom, float64 -------------------------------

def reference_held(scene, g, samples, compliance):
    """The held-item rule in float64 numpy, vertical extents from MuJoCo's mju_rayGeom."""
    c = np.asarray(g.centre, float)
    u = np.array([np.cos(g.yaw), np.sin(g.yaw), 0.0])
    s = np.linspace(-0.5, 0.5, samples) * (float(g.width) + compliance)
    line = c + s[:, None] * u
    best, best_h, best_inside = NO_ITEM, -np.inf, None
    for j in np.flatnonzero(scene.active):
        args = (np.asarray(scene.pos[j], float), np.asarray(scene.rot[j], float).ravel(),
                np.asarray(scene.size[j], float))
        top, bot = np.full(samples, np.nan), np.full(samples, np.nan)
        for i, p in enumerate(line):
            d = mujoco.mju_rayGeom(*args, np.array([p[0], p[1], 2.0]), np.array([0, 0, -1.0]),
                                   int(scene.geom_type[j]))
            e = mujoco.mju_rayGeom(*args, np.array([p[0], p[1], -1.0]), np.array([0, 0, 1.0]),
                                   int(scene.geom_type[j]))
            if d >= 0 and e >= 0:
                top[i], bot[i] = 2.0 - d, -1.0 + e
        over = np.nan_to_num(top, nan=-np.inf) > c[2]
        if over.any() and np.max(top[over]) > best_h:
            best, best_h = j, np.max(top[over])
            best_inside = (np.nan_to_num(top, nan=-np.inf) >= c[2]) & (
                np.nan_to_num(bot, nan=np.inf) <= c[2])
    if best == NO_ITEM or not g.valid or not best_inside.any() or best_inside[0] \
            or best_inside[-1]:
        return NO_ITEM
    return best


def random_scene(rng):
    """2-5 library items, some stacked on others, random yaws."""
    names = rng.choice([it.name for it in LIBRARY], size=rng.integers(2, 6))
    objects, tops = [], []
    for name in names:
        it = LIBRARY[NAMES[name]]
        half = it.size[0] if it.geom_type != 6 else it.size[2]
        if tops and rng.uniform() < 0.5:   # on top of an earlier item
            base = objects[rng.integers(len(objects))]
            xy = np.asarray(base[1][:2]) + rng.normal(0, 0.02, 2)
            z = max(tops) + half
        else:
            xy, z = rng.uniform(-0.25, 0.25, 2), half
        objects.append((name, (xy[0], xy[1], z), rng.uniform(0, np.pi)))
        tops.append(z + half)
    return make_scene(objects)


@pytest.mark.parametrize("seed", range(12))
def test_held_object_matches_mujoco_ray_geometry(seed):
    rng = np.random.default_rng(seed)
    scene, _ = random_scene(rng)
    for _ in range(8):
        j = rng.choice(np.flatnonzero(scene.active))
        c = np.asarray(scene.pos[j]) + np.append(rng.normal(0, 0.02, 2), rng.normal(0, 0.015))
        g = grasp(c, rng.uniform(0, np.pi), rng.uniform(0.02, 0.085), rng.uniform() < 0.9)
        want = reference_held(scene, g, 64, CFG.retrieval.grip_compliance)
        assert int(HELD(scene, jax.tree.map(jnp.asarray, g), 64,
                        CFG.retrieval.grip_compliance)) == want


@pytest.mark.parametrize("height, want", [(0.06, 1), (0.02, NO_ITEM), (0.2, NO_ITEM)])
def test_top_most_spanning_item_is_held(height, want):
    """A sponge on a chalk box: at the sponge's height the sponge; at the box's height the
    fingers stop on the sponge above it; above everything nothing."""
    scene, _ = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                           ("sponge", (0.0, 0.0, 0.06), 0.0)])
    g = grasp((0.0, 0.0, height), yaw=np.pi / 2, width=0.085)
    got = int(HELD(scene, jax.tree.map(jnp.asarray, g), 64, 0.0))
    assert got == want == reference_held(scene, g, 64, 0.0)


@pytest.mark.parametrize("yaw, width, compliance", [(0.0, 0.085, 0.0), (np.pi / 2, 0.085, 0.0),
                                                     (np.pi / 2, 0.05, 0.0),
                                                     (0.0, 0.085, 0.06)])
def test_stroke_limit(yaw, width, compliance):
    """A 9 x 6 cm chalk box: across its 6 cm side it fits an 8.5 cm opening, along its 9 cm
    side or in a 5 cm opening it does not, unless the items give (grip_compliance)."""
    scene, _ = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0)])
    g = grasp((0.0, 0.0, 0.02), yaw=yaw, width=width)
    got = int(HELD(scene, jax.tree.map(jnp.asarray, g), 64, compliance))
    chord = 0.09 if abs(np.cos(yaw)) > 0.5 else 0.06
    assert got == (0 if chord < width + compliance else NO_ITEM)
    assert got == reference_held(scene, g, 64, compliance)


def test_closing_line_spans_the_opening():
    g = jax.tree.map(jnp.asarray, grasp((0.1, -0.2, 0.03), yaw=0.7, width=0.08))
    line = np.asarray(closing_line(g, 5, 0.02))
    assert np.allclose(np.linalg.norm(line[-1] - line[0]), 0.1, atol=1e-6)
    assert np.allclose(line.mean(0), [0.1, -0.2, 0.03], atol=1e-6)


# --- Physics: lift and re-settle ----------------------------------------------------------------

def test_resettle_pose_conversion_matches_mujoco():
    """One physics step from rest: poses come back as MuJoCo's own scene_from_mujoco sees
    them (quaternions from rotations and back), to within what one step moves."""
    bank = load_bank(ROOT / "data/eval_nlos_one_pile.npz")
    scene, items = bank.scene(0), bank.item[0]
    after = resettle(scene, items, CFG, steps=1)
    act = np.flatnonzero(scene.active)
    model = build_model([int(items[j]) for j in act], CFG)
    data = mujoco.MjData(model)
    for k, j in enumerate(act):
        data.qpos[7 * k:7 * k + 3] = scene.pos[j]
        mujoco.mju_mat2Quat(data.qpos[7 * k + 3:7 * k + 7], scene.rot[j].astype(float).ravel())
    mujoco.mj_kinematics(model, data)
    ref = scene_from_mujoco(model, data)
    assert np.allclose(ref.pos, scene.pos[act], atol=1e-6)
    assert np.allclose(ref.rot, scene.rot[act], atol=1e-5)
    assert np.allclose(after.pos[act], scene.pos[act], atol=1e-3)


def test_lift_removes_exactly_the_held_item_and_the_rest_resettles():
    bank = load_bank(ROOT / "data/eval_nlos_one_pile.npz")
    env = quiet_env()
    task = bank.task(1)
    state = env.reset(task, bank.item[1], int(bank.target[1]), np.asarray(task.tag))
    plan = depth_planner()
    cam_pos, cam_rot = view(state.estimate)
    g = plan(env.capture(jax.random.PRNGKey(0), state, cam_pos, cam_rot), cam_pos, cam_rot,
             state.estimate, state.avoid)
    before = np.asarray(state.task.scene.active)
    new, held = env.execute(state, g)
    assert held != NO_ITEM and held != state.target   # the cover over the target
    after = np.asarray(new.task.scene.active)
    assert not after[held] and before[held]
    assert np.array_equal(np.delete(after, held), np.delete(before, held))
    for leaf in jax.tree.leaves(new.task):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    assert np.all(np.asarray(new.task.scene.pos)[after, 2] > 0.0)
    moved = np.linalg.norm(np.asarray(new.task.scene.pos) - np.asarray(task.scene.pos), axis=1)
    assert moved[after].max() < 0.1   # the pile settles; nothing flies off
    assert (new.picks, new.attempts, new.empty_streak) == (1, 1, 0)


# --- Verification and re-localization --------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_verify_functions_against_numpy(seed):
    rng = np.random.default_rng(seed)
    tx, rx, p = rng.normal(size=(3, 3))
    ref = np.linalg.norm(p - tx) + np.linalg.norm(p - rx)
    tol = 0.1
    for delta in (0.0, 0.05, 0.099, 0.101, 0.3, -0.2):
        for valid in (True, False):
            reading = RangeReading(round_trip=jnp.float32(ref + delta), snr_db=jnp.float32(10),
                                   valid=jnp.asarray(valid))
            near = abs(delta) <= tol
            assert bool(hold_verified(reading, p, tx, rx, tol)) == (valid and near)
            assert bool(target_moved(reading, p, tx, rx, tol)) == (valid and not near)


@pytest.mark.parametrize("seed", range(8))
def test_checks_of_several_readings_against_numpy(seed):
    """any_hold_verified (readings from one pose) and hold_decided (one reading per pose)
    against a numpy reading of their rules."""
    rng = np.random.default_rng(seed)
    n, tol = 4, 0.1
    tx, rx, tips = rng.normal(size=(3, n, 3))
    delta = rng.choice([0.0, 0.05, -0.08, 0.2, -0.3], size=n)
    valid = rng.random(n) < 0.6
    near = np.abs(delta) <= tol

    def readings(ref):
        return RangeReading(round_trip=jnp.asarray(ref + delta, jnp.float32),
                            snr_db=jnp.zeros(n), valid=jnp.asarray(valid))

    one = np.linalg.norm(tips[0] - tx[0]) + np.linalg.norm(tips[0] - rx[0])
    index, ok = any_hold_verified(readings(np.full(n, one)), tips[0], tx[0], rx[0], tol)
    match = valid & near
    want = np.argmax(match) if match.any() else (np.argmax(valid) if valid.any() else 0)
    assert bool(ok) == match.any() and int(index) == want

    each = np.linalg.norm(tips - tx, axis=1) + np.linalg.norm(tips - rx, axis=1)
    index, held = hold_decided(readings(each), tips, tx, rx, tol)
    first = np.argmax(valid) if valid.any() else 0
    assert int(index) == first
    assert bool(held) == (bool(near[first]) if valid.any() else True)


@pytest.mark.parametrize("tag_axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)])
def test_verification_tells_target_from_distractor(tag_axis):
    """Lifting the target verifies; lifting the item beside it does not. Where the held tag is
    unreadable (its dipole across the antennas), the readings from beside the pile decide."""
    from envs.search import antennas
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.2, 0.1, 0.02), 0.0)])
    task = Task(scene=scene, tag=np.array([0.0, 0.0, 0.03], np.float32),
                tag_axis=np.asarray(tag_axis, np.float32))
    start = env.reset(task, items, 0, task.tag)
    for slot, want in ((0, True), (1, False)):
        g = grasp(scene.pos[slot], yaw=np.pi / 2)
        state, held = env.execute(start, g)
        assert held == slot
        reading, ok = env.verify(jax.random.PRNGKey(2), state, g)
        if bool(reading.valid):
            assert ok == want
            tx, rx, _ = antennas(env.cfg, env.lifted_wrist(jax.tree.map(jnp.asarray, g)),
                                 jnp.asarray(g.yaw))
            expected = round_trip_distance(jnp.asarray(g.centre) + jnp.array([0, 0, 0.2]),
                                           tx, rx)
            assert (abs(float(reading.round_trip - expected)) < 0.02) == want
        else:
            assert env.absent(jax.random.PRNGKey(3), state, g, held)[1] == want


_QUIET = []


def quiet_env():
    """One RetrievalEnv (compiled once) with near-exact readings."""
    if not _QUIET:
        _QUIET.append(RetrievalEnv(dataclasses.replace(CFG, rf=QUIET_RF), INTR))
    return _QUIET[0]


def test_loop_ends_in_success_on_a_verified_target():
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.0, 0.0, 0.06), 0.0)])
    state = env_state(env, scene, items, 0, tag=np.array([0.0, 0.0, 0.03]))
    state, events = run_retrieval(env, jax.random.PRNGKey(0), state, None, view,
                                  depth_planner())
    held = [e["held"] for e in events if e["kind"] == "grasp"]
    assert held == [1, 0] and state.success and state.set_aside[1]
    assert episode_metrics(state)["efficiency"] == pytest.approx(0.5)


def test_abort_after_three_consecutive_empty_grasps():
    env = quiet_env()
    limit = env.cfg.retrieval.max_empty_grasps
    assert limit == 3   # §9.5
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0)])
    state = env_state(env, scene, items, 0)
    above = lambda depth, cam_pos, cam_rot, aim, avoid: grasp(np.asarray(aim) + [0, 0, 0.5])
    state, events = run_retrieval(env, jax.random.PRNGKey(0), state, None, view, above)
    m = episode_metrics(state)
    assert (m["attempts"], m["picks"], m["aborted"], m["success"]) == (limit, 0, True, False)
    assert sum(e["kind"] == "grasp" for e in events) == limit


@pytest.mark.parametrize("offset, calls", [(0.0, 0), (0.15, 1)])
def test_relocalizes_when_the_target_moved(offset, calls):
    """An estimate 15 cm above the tag reads as a moved target before the retry: one new
    localization round puts the estimate on the tag, and the next re-range agrees. The round
    clears the empty grasps the planner avoids."""
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0)])
    tag = np.array([0.0, 0.0, 0.03], np.float32)
    state = env_state(env, scene, items, 0, estimate=tag + [0, 0, offset], tag=tag)
    asked = []

    def localize(key, task):
        asked.append(np.asarray(task.tag))
        return np.asarray(task.tag)

    avoided = []

    def above(depth, cam_pos, cam_rot, aim, avoid):
        avoided.append(int(np.sum(avoid[1])))
        return grasp(np.asarray(aim) + [0, 0, 0.5])

    state, events = run_retrieval(env, jax.random.PRNGKey(0), state, localize, view, above)
    assert avoided == ([0, 0, 1] if calls else [0, 1, 2])
    assert len(asked) == calls and state.localizations == 1 + calls
    assert np.allclose(state.estimate, tag + [0, 0, offset * (1 - calls)], atol=1e-6)
    moved = [e["moved"] for e in events if e["kind"] == "rerange"]
    assert moved[0] == (calls > 0) and not any(moved[1:])


def test_the_avoid_buffer_keeps_the_empty_grasps_until_a_lift():
    """Empty valid grasps enter the buffer newest first (the oldest drops out when full), an
    invalid one tried no place and enters none, and a lift clears it."""
    env = quiet_env()
    k = env.cfg.retrieval.max_empty_grasps
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.2, 0.1, 0.02), 0.0)])
    state = env_state(env, scene, items, 0)
    assert state.avoid[0].shape == (k, 3) and not state.avoid[1].any()
    tried = []
    for i in range(k + 1):
        centre = np.array([0.01 * i, -0.02, 0.5], np.float32)   # far above everything
        state, held = env.execute(state, grasp(centre))
        assert held == NO_ITEM
        tried.insert(0, centre)
        state, _ = env.execute(state, grasp(centre + 0.1, valid=False))
        want = np.stack(tried[:k])
        assert state.avoid[1].sum() == len(want) and state.avoid[1][:len(want)].all()
        np.testing.assert_array_equal(state.avoid[0][:len(want)], want)
    state, held = env.execute(state, grasp(scene.pos[1], yaw=np.pi / 2))
    assert held == 1 and not state.avoid[1].any() and state.empty_streak == 0


def test_retries_grasp_away_from_the_empty_grasps():
    """GG-CNN on a shipped NLOS scene, each grasp raised out of reach so that it lifts
    nothing: every retry's centre keeps the exclusion radius (x-y) from the grasps before it,
    and the jitted planner agrees with plan_grasp unjitted on what it saw."""
    from agents.evaluation.retrieval import grasp_planner
    from agents.grasping.ggcnn import SHIPPED, load_ggcnn
    from agents.grasping.planner import grasp_camera_pose, plan_grasp
    network, params, _ = load_ggcnn(SHIPPED, CFG)
    env = quiet_env()
    bank = load_bank(ROOT / "data/eval_nlos_one_pile.npz")
    task = bank.task(1)
    state = env.reset(task, bank.item[1], int(bank.target[1]), np.asarray(task.tag))
    view_gg, plan_gg = grasp_planner(CFG, network, params)
    calls = []

    def raised(depth, cam_pos, cam_rot, aim, avoid):
        g = plan_gg(depth, cam_pos, cam_rot, aim, avoid)
        calls.append((depth, cam_pos, cam_rot, aim, avoid, g))
        return g.replace(centre=g.centre + jnp.array([0.0, 0.0, 0.5]))

    state, events = run_retrieval(env, jax.random.PRNGKey(0), state, None, view_gg, raised)
    centres = [np.asarray(e["grasp"].centre) for e in events if e["kind"] == "grasp"]
    assert len(centres) == CFG.retrieval.max_empty_grasps and state.aborted
    radius = CFG.grasp.retry_exclusion_radius
    for i, c in enumerate(centres):
        for before in centres[:i]:
            assert np.hypot(*(c[:2] - before[:2])) >= radius
    for depth, cam_pos, cam_rot, aim, avoid, g in calls:
        np.testing.assert_allclose(cam_pos, np.asarray(grasp_camera_pose(CFG, jnp.asarray(
            aim))[0]), atol=1e-6)
        ref = plan_grasp(network, params, CFG, jnp.asarray(depth), jnp.asarray(cam_pos),
                         jnp.asarray(cam_rot), jnp.asarray(aim, jnp.float32),
                         avoid=tuple(jnp.asarray(a) for a in avoid))
        for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(g)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


@pytest.mark.parametrize("picks, success, want", [(1, True, 1.0), (3, True, 1 / 3),
                                                  (4, False, 0.0), (0, False, 0.0)])
def test_retrieval_efficiency(picks, success, want):
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0)])
    state = env_state(env, scene, items, 0).replace(picks=picks, success=success, done=True)
    assert episode_metrics(state)["efficiency"] == pytest.approx(want)


# --- The vision-only baseline -------------------------------------------------------------------

def test_mechanical_search_exposes_a_buried_target():
    """A chalk box under a sponge under a toy block, and a ball aside: the baseline removes
    the pile's top items until the box shows, then lifts it."""
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.1, 0.0205), 0.3),
                               ("sponge", (0.0, 0.1, 0.0615), 0.3),
                               ("toy_block", (0.01, 0.1, 0.1025), 0.0),
                               ("tennis_ball", (-0.2, -0.3, 0.033), 0.0)])
    scene = resettle(scene, items, CFG, 300)
    assert not target_visible(scene, 0, CFG)
    state = env_state(env, scene, items, 0)
    state, events = run_mechanical_search(env, jax.random.PRNGKey(0), state, view,
                                          depth_planner())
    held = [e["held"] for e in events]
    assert state.success and held[-1] == 0 and len(held) >= 2
    assert events[-1]["visible"] and not events[0]["visible"]
    assert 3 not in held   # the ball beside the pile stays


# --- Localization trace, figure numbers -----------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_summaries_recompute_from_episodes(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 30))
    eps = {"picks": rng.integers(0, 8, n), "success": rng.uniform(size=n) < 0.7}
    eps["efficiency"] = np.where(eps["success"], 1 / np.maximum(eps["picks"], 1), 0.0)
    s = picks_summary(eps)
    ok = eps["success"]
    assert (s["n"], s["successes"]) == (n, int(ok.sum()))
    if ok.any():
        assert s["median_picks"] == np.median(eps["picks"][ok])
        assert s["p90_picks"] == pytest.approx(np.percentile(eps["picks"][ok], 90))
    e = efficiency_summary(eps)
    half = 1.96 * np.std(eps["efficiency"], ddof=1) / np.sqrt(n)
    assert e["mean_efficiency"] == pytest.approx(np.mean(eps["efficiency"]))
    assert e["ci95_high"] - e["ci95_low"] == pytest.approx(2 * half)
    cats = by_category({"nlos_one_pile": eps, "los_scattered": eps}, picks_summary)
    assert list(cats) == ["los_scattered", "nlos_one_pile"]   # Fig. 7 order


@pytest.fixture(scope="module")
def tiny_banks(tmp_path_factory):
    from envs.scenes import save_bank
    out = tmp_path_factory.mktemp("banks")
    paths = []
    for cat, i in (("nlos_two_piles", 5), ("los_scattered", 1)):
        bank = load_bank(ROOT / f"data/eval_{cat}.npz")
        one = dataclasses.replace(bank, header={**bank.header, "count": 1}, **{
            f.name: getattr(bank, f.name)[i:i + 1] for f in dataclasses.fields(bank)
            if f.name != "header"})
        paths.append(save_bank(one, out / f"{cat}.npz"))
    return paths


@pytest.mark.slow
def test_end_to_end_retrieval_and_figures(tiny_banks, tmp_path):
    """The shipped policy localizes and the loop declutters a shipped NLOS scene (a cover
    first) and retrieves its target, with the depth planner above in place of GG-CNN (whose
    grasps the demo runs); the JSON numbers recompute from episodes.npz."""
    result = run_retrieval_eval(None, ROOT / "checkpoints/policy.msgpack", None, tiny_banks, 0,
                                tmp_path, planner=(view, depth_planner()))
    for path, record in zip(tiny_banks, result["banks"]):   # what the report will state
        header = load_bank(path).header
        assert record == {"path": repo_relative(path), "category": header["category"],
                          "scenes": 1, "bank_seed": header["seed"],
                          "generator_version": header["generator_version"]}
    eps = np.load(tmp_path / "episodes.npz")
    assert bool(eps["rfusion.nlos_two_piles.success"][0])
    assert int(eps["rfusion.nlos_two_piles.picks"][0]) >= 2   # a cover first, then the target
    # what was written recomputes from the per-episode arrays
    written = {}
    for name in ("fig10", "fig14", "table2"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
        written[name] = json.loads((tmp_path / f"{name}.json").read_text())
    for method in ("rfusion", "vision_only"):
        for cat in ("nlos_two_piles", "los_scattered"):
            per = {k: eps[f"{method}.{cat}.{k}"] for k in ("picks", "success")}
            assert written["fig14"][method][cat] == pytest.approx(picks_summary(per),
                                                                 nan_ok=True)
    assert written["table2"]["rfusion"]["nlos_two_piles"]["success_rate"] == pytest.approx(
        float(np.mean(eps["rfusion.nlos_two_piles.success"])))
    for cm, row in written["fig10"]["rfusion"].items():
        assert row["mean_efficiency"] == pytest.approx(
            float(np.mean(eps[f"injected_{cm}cm.efficiency"])))


def test_relocalizes_when_the_planner_finds_nothing_at_the_estimate():
    """An estimate 30 cm off the item, over the bare table, whose re-range reads nothing: the
    planner finds nothing to grasp there, so a new localization round is called (before, the
    same empty plan repeated until the abort), and the item is retrieved at the new estimate."""
    env = quiet_env()
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0)])
    tag = np.array([0.0, 0.0, 0.03], np.float32)
    state = env_state(env, scene, items, 0, estimate=tag + [0.3, 0.0, 0.0], tag=tag)
    unread = env.rerange(jax.random.PRNGKey(0), state)[0]
    unread = jax.tree.map(lambda x: np.zeros_like(x), unread)
    env_rerange = env.rerange
    env.rerange = lambda key, st: (unread, False)      # the tag unreadable from above
    try:
        state, events = run_retrieval(env, jax.random.PRNGKey(0), state,
                                      lambda key, task: np.asarray(task.tag), view,
                                      depth_planner())
    finally:
        env.rerange = env_rerange
    kinds = [e["kind"] for e in events]
    assert kinds == ["grasp", "rerange", "localize", "grasp"]
    assert state.success and state.localizations == 2 and state.attempts == 2
