"""The search environment: shapes, no NaN, one trace, travel bookkeeping, candidates."""

from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.search import OBS_SIZE, SearchEnv, Task, action_grid, stratified_sample
from rfusion_jax.config import load_config
from rfusion_jax.rf import round_trip_distance
from rfusion_jax.types import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE, Scene

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs/smoke.yaml")
ENV = SearchEnv(CFG)


def random_task(seed: int, n_objects: int = 8, slots: int = 10) -> Task:
    """Random boxes, balls and capsules resting on the table; the tag inside object 0."""
    rng = np.random.default_rng(seed)
    geom_type = np.full(slots, GEOM_SPHERE, np.int32)
    size = np.full((slots, 3), 0.01, np.float32)
    pos = np.zeros((slots, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (slots, 1, 1))
    active = np.arange(slots) < n_objects
    for i in range(n_objects):
        kind = rng.choice([GEOM_BOX, GEOM_SPHERE, GEOM_CAPSULE])
        a = rng.uniform(0, np.pi)
        rot[i] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        if kind == GEOM_BOX:
            size[i] = rng.uniform([0.02, 0.02, 0.015], [0.08, 0.06, 0.05])
            h = size[i, 2]
        elif kind == GEOM_SPHERE:
            size[i] = [rng.uniform(0.02, 0.05), 0, 0]
            h = size[i, 0]
        else:  # a capsule lying on its side: its axis along the slot's x
            size[i] = [rng.uniform(0.015, 0.03), rng.uniform(0.03, 0.08), 0]
            rot[i] = rot[i] @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], np.float32)
            h = size[i, 0]
        geom_type[i] = kind
        pos[i] = [rng.uniform(-0.3, 0.3), rng.uniform(-0.45, 0.45), h]
    scene = Scene(geom_type=jnp.asarray(geom_type), size=jnp.asarray(size),
                  pos=jnp.asarray(pos), rot=jnp.asarray(rot), active=jnp.asarray(active),
                  table_active=jnp.asarray(True), table_half=jnp.zeros(2))
    axis = rng.normal(size=3)
    axis[2] *= 0.3
    return Task(scene=scene, tag=jnp.asarray(pos[0] - [0, 0, 0.005], jnp.float32),
                tag_axis=jnp.asarray(axis / np.linalg.norm(axis), jnp.float32))


def stack(tasks):
    return jax.tree.map(lambda *x: jnp.stack(x), *tasks)


def rollout(env, key, task, steps):
    k_reset, k_run = jax.random.split(key)
    state, obs = env.reset(k_reset, task)

    def body(state, k):
        k_act, k_step = jax.random.split(k)
        action = jax.random.randint(k_act, (), 0, env.num_actions)
        new, obs, reward, done, info = env.step(k_step, state, action)
        return new, (new, obs, reward, done, info, state.done)

    _, out = jax.lax.scan(body, state, jax.random.split(k_run, steps))
    return state, obs, out


_ROLL = jax.jit(jax.vmap(lambda k, t: rollout(ENV, k, t, 2 * CFG.env.max_vantage_points)))
TASKS = stack([random_task(s) for s in range(16)])
KEYS = jax.random.split(jax.random.PRNGKey(0), 16)


@pytest.fixture(scope="module")
def rollouts():
    return _ROLL(KEYS, TASKS)


def test_shapes_and_dtypes(rollouts):
    state0, obs0, (states, obs, reward, done, info, _) = rollouts
    t = 2 * CFG.env.max_vantage_points
    assert obs0.shape == (16, OBS_SIZE) and obs0.dtype == jnp.float32
    assert obs.shape == (16, t, OBS_SIZE) and reward.shape == (16, t) and done.dtype == bool
    assert state0.possible.shape == (16, ENV.grid.num_voxels)
    assert state0.violations.dtype == jnp.uint8 and state0.t.dtype == jnp.int32
    assert info["error_xyz"].shape == (16, t, 3)
    assert ENV.num_actions == int(np.prod(CFG.env.grid_shape)) == 75  # §4.2, fn. 6: 5 x 5 x 3


def test_no_nan_over_long_random_rollouts(rollouts):
    for leaf in jax.tree.leaves(rollouts):
        assert not np.any(np.isnan(np.asarray(leaf, np.float32)))


def test_reset_and_step_trace_once():
    chex.clear_trace_counter()
    reset = jax.jit(chex.assert_max_traces(ENV.reset, n=1))
    step = jax.jit(chex.assert_max_traces(ENV.step, n=1))
    for i in range(3):
        task = jax.tree.map(lambda x: x[i], TASKS)
        state, _ = reset(KEYS[i], task)
        for a in (0, 37, 74):
            state, *_ = step(KEYS[i], state, jnp.int32(a))


def test_episodes_end_and_pay_once(rollouts):
    _, _, (states, obs, reward, done, info, was_done) = rollouts
    done, was_done, reward = map(np.asarray, (done, was_done, reward))
    # every episode ends within the slots (the first vantage point is taken at reset)
    assert np.all(done[:, CFG.env.max_vantage_points - 2])
    paid = (reward != 0).sum(axis=1)
    assert np.all(paid <= 1)
    assert np.all(reward[was_done] == 0)          # nothing after the end
    vp = np.asarray(info["vantage_points"])
    assert np.all(vp <= CFG.env.max_vantage_points)


def test_travelled_is_the_sum_of_the_straight_moves(rollouts):
    state0, _, (states, _, _, _, info, _) = rollouts
    wrists = np.concatenate([np.asarray(state0.wrist)[:, None], np.asarray(states.wrist)], 1)
    moves = np.linalg.norm(np.diff(wrists, axis=1), axis=-1).sum(axis=1)
    np.testing.assert_allclose(np.asarray(states.travelled)[:, -1], moves, rtol=1e-5, atol=1e-5)
    # info's travel adds the final move to the pre-grasp pose above the estimate
    grasp = np.asarray(states.estimate)[:, -1] + [0, 0, CFG.env.pregrasp_height]
    last = np.asarray(states.wrist)[:, -1]
    np.testing.assert_allclose(np.asarray(info["travelled"])[:, -1],
                               moves + np.linalg.norm(grasp - last, axis=-1), rtol=1e-5)


def test_moves_follow_the_action_grid_inside_the_reach_box():
    state, _ = jax.jit(ENV.reset)(KEYS[0], jax.tree.map(lambda x: x[0], TASKS))
    grid = np.asarray(action_grid(CFG))
    lo, hi = np.array(CFG.workspace.reach_lower), np.array(CFG.workspace.reach_upper)
    step = jax.jit(ENV.step)
    for a in (0, 12, 37, 74):
        new, *_ = step(KEYS[1], state, jnp.int32(a))
        expect = np.clip(np.asarray(state.wrist) + grid[a], lo, hi)
        np.testing.assert_allclose(np.asarray(new.wrist), expect, atol=1e-6)


def test_true_tag_stays_a_candidate_while_readings_are_within_tolerance(rollouts):
    _, _, (states, *_rest) = rollouts
    centres = ENV.grid.centres()
    h = ENV.grid.resolution
    tags = np.asarray(TASKS.tag)
    lo = np.array(ENV.grid.bounds[0])
    idx = np.floor((tags - lo) / h).astype(int)
    nx, ny, nz = ENV.grid.shape
    flat = (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]
    assert np.all(np.abs(centres[flat] - tags) <= h / 2 + 1e-6)
    cand = np.asarray(jax.vmap(jax.vmap(ENV.candidates))(states))  # (B, T, V)
    rt_true = np.asarray(jax.vmap(jax.vmap(jax.vmap(round_trip_distance, (None, 0, 0)),
                                           (None, 0, 0)))(TASKS.tag, states.tx, states.rx))
    err = np.abs(np.asarray(states.round_trip) - rt_true)
    bad = (err >= CFG.rf.delta) & np.asarray(states.valid)
    checked = 0
    for b in range(16):
        for t in range(cand.shape[1]):
            if bad[b, t].sum() <= CFG.fusion.max_outlier_readings:
                assert cand[b, t, flat[b]], (b, t)
                checked += 1
    assert checked > 100


def test_candidate_volume_never_grows(rollouts):
    _, _, (states, *_rest) = rollouts
    cand = np.asarray(jax.vmap(jax.vmap(ENV.candidates))(states))
    assert np.all(cand[:, 1:] <= cand[:, :-1])


def test_stratified_sample_covers_the_mask():
    mask = jnp.zeros(1000, bool).at[jnp.array([3, 500, 501, 999])].set(True)
    idx, ok = stratified_sample(jax.random.PRNGKey(0), mask, 64)
    assert bool(ok) and set(np.asarray(idx).tolist()) == {3, 500, 501, 999}
    _, ok = stratified_sample(jax.random.PRNGKey(0), jnp.zeros(10, bool), 4)
    assert not bool(ok)


# The restart logic does not depend on the camera: without it the step compiles in a fraction
NO_VISION_ENV = SearchEnv(load_config(ROOT / "configs/smoke.yaml", ["env.use_vision=false"]))
_OBS = jax.jit(jax.vmap(NO_VISION_ENV.observation))


def _auto_reset_run(num_envs: int, num_resets: int, steps: int, seed: int = 0):
    """Random actions through `auto_reset` over the 16 random tasks, drawn uniformly for each
    start; per step (states before, states after, obs, reward, done, live, next task indices)."""
    from envs.search import auto_reset

    step = jax.jit(auto_reset(NO_VISION_ENV))
    key = jax.random.PRNGKey(seed)
    n_tasks = jax.tree.leaves(TASKS)[0].shape[0]
    pick = lambda k, n: jax.random.randint(k, (n,), 0, n_tasks)
    idx = pick(key, num_envs)
    states, _ = jax.jit(jax.vmap(NO_VISION_ENV.reset))(jax.random.split(key, num_envs),
                                             jax.tree.map(lambda x: x[idx], TASKS))
    trace = []
    for i in range(steps):
        k_act, k_task, k_step = jax.random.split(jax.random.fold_in(key, i), 3)
        nxt = pick(k_task, num_resets)
        actions = jax.random.randint(k_act, (num_envs,), 0, ENV.num_actions)
        before = states
        states, obs, reward, done, info, live = step(k_step, states, actions,
                                                     jax.tree.map(lambda x: x[nxt], TASKS))
        trace.append((before, states, obs, reward, done, live, nxt))
    return trace


def _task_of(tags):
    """Index into TASKS of each tag (rows of TASKS.tag are distinct)."""
    d = np.linalg.norm(np.asarray(tags)[:, None] - np.asarray(TASKS.tag)[None], axis=-1)
    assert np.all(d.min(1) < 1e-7)
    return d.argmin(1)


def test_auto_reset_with_few_starts_keeps_every_episode_fresh_and_whole():
    """R = 2 fresh starts per step for 8 environments: episodes wait for a start rather than
    share one, a waiting environment takes no step, and every episode still starts at its own
    uniformly drawn task and start pose, runs from t = 1 and ends exactly once."""
    trace = _auto_reset_run(8, 2, 40, seed=3)
    started_tasks, waited, starts = [], 0, []
    for before, after, obs, reward, done, live, nxt in trace:
        live, done = np.asarray(live), np.asarray(done)
        np.testing.assert_array_equal(live, ~np.asarray(before.done))
        waiting = ~live & np.asarray(after.done)  # still without a start
        waited += int(np.sum(~live))
        for leaf_b, leaf_a in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
            np.testing.assert_array_equal(np.asarray(leaf_a)[waiting], np.asarray(leaf_b)[waiting])
        assert np.all(np.asarray(reward)[~live] == 0) and not np.any(done & ~live)
        new = np.flatnonzero(np.asarray(after.t) == 1)  # a step in an episode makes t >= 2
        over = np.asarray(after.done) | (np.asarray(after.t) == 1)
        assert len(new) == min(int(over.sum()), 2)  # every start is used while any is over
        np.testing.assert_array_equal(_task_of(after.task.tag[new]), np.asarray(nxt)[:len(new)])
        np.testing.assert_allclose(np.asarray(obs)[new], np.asarray(_OBS(after))[new],
                                   rtol=1e-5, atol=1e-7)
        started_tasks += list(np.asarray(nxt)[:len(new)])
        starts += [np.asarray(after.wrists[i, 0]) for i in new]
    assert waited > 0, "the test needs environments that wait"
    assert len(started_tasks) >= 20
    assert len({tuple(np.round(s, 6)) for s in starts}) == len(starts)  # no start is shared
    lo, hi = np.asarray(CFG.workspace.reach_lower), np.asarray(CFG.workspace.reach_upper)
    assert np.all((np.stack(starts) >= lo - 1e-6) & (np.stack(starts) <= hi + 1e-6))


EVAL_CFG = load_config(ROOT / "configs/default.yaml", ["fusion.voxel_size=0.03",
                                                        "camera.width=32", "camera.height=20"])
EVAL_ENV = SearchEnv(EVAL_CFG)
CATEGORIES = ["los_scattered", "los_one_pile", "nlos_one_pile", "nlos_two_piles",
              "nlos_big_small_pile"]


def test_no_nan_over_random_rollouts_on_every_category():
    from envs.scenes import load_bank

    roll = jax.jit(jax.vmap(lambda k, t: rollout(EVAL_ENV, k, t, 15)))
    for category in CATEGORIES:
        bank = load_bank(ROOT / f"data/eval_{category}.npz", expect_category=category)
        tasks = bank.tasks(np.arange(8))
        out = roll(jax.random.split(jax.random.PRNGKey(1), 8), tasks)
        for leaf in jax.tree.leaves(out):
            assert not np.any(np.isnan(np.asarray(leaf, np.float32))), category


def test_array_scan_localizes_within_3cm_median_on_the_evaluation_bank():
    from agents.search.baselines import array_scan
    from envs.scenes import load_bank

    scan = jax.jit(jax.vmap(lambda k, t: EVAL_ENV.info(array_scan(EVAL_ENV, k, t))))
    errors = []
    for category in CATEGORIES:
        bank = load_bank(ROOT / f"data/eval_{category}.npz", expect_category=category)
        info = scan(jax.random.split(jax.random.PRNGKey(2), 12), bank.tasks(np.arange(12)))
        assert np.all(np.asarray(info["vantage_points"]) == 10)
        errors.append(np.asarray(info["error"]))
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.03, np.median(errors)


def test_action_grid_is_the_papers_75_moves():
    grid = np.asarray(action_grid(load_config(ROOT / "configs/paper.yaml")))
    assert grid.shape == (75, 3)
    for axis, step, half in zip(range(3), (0.1, 0.15, 0.025), (0.2, 0.3, 0.025)):
        values = np.unique(grid[:, axis].round(6))
        np.testing.assert_allclose(values, np.arange(-half, half + 1e-9, step), atol=1e-6)
