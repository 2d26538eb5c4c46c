"""The viewer draws the environment's own states: what it shows is what `SearchEnv` holds."""

import jax
import numpy as np

from agents.search.baselines import array_scan
from envs.scenes import load_bank
from envs.search import SearchEnv, camera_pose
from envs.viewer import save_search_figure, state_panels
from rfusion_jax.camera import render_depth
from rfusion_jax.config import load_config
from rfusion_jax.files import REPO_ROOT


def test_the_fusion_figure_draws_the_state_of_a_real_episode(tmp_path):
    env = SearchEnv(load_config(REPO_ROOT / "configs/smoke.yaml", ["env.max_vantage_points=10"]))
    bank = load_bank(REPO_ROOT / "data/eval_nlos_one_pile.npz")
    state = jax.jit(lambda k, t: array_scan(env, k, t))(jax.random.PRNGKey(3), bank.task(0))
    panels = state_panels(env, state)
    t = int(state.t)
    assert t == 10  # the start and the nine points
    assert panels["depth"].shape == (t, env.intrinsics.height, env.intrinsics.width)
    # the candidates, readings and estimate drawn are the state's own
    np.testing.assert_array_equal(panels["candidates"], np.asarray(env.candidates(state)))
    np.testing.assert_array_equal(panels["readings"].round_trip, np.asarray(state.round_trip[:t]))
    np.testing.assert_array_equal(panels["tx"], np.asarray(state.tx[:t]))
    assert (panels["estimate"] is None) != bool(state.estimate_ok)
    # every candidate is coloured by a valid cluster, nothing else is
    ids = panels["cluster_ids"]
    assert np.all((ids >= 0) == panels["candidates"])
    assert np.all(np.asarray(state.centre_valid)[ids[ids >= 0]])
    # the last view is the scene seen from the state's last vantage point
    pos, rot = camera_pose(env.cfg, state.wrists[t - 1], state.yaws[t - 1])
    np.testing.assert_allclose(panels["depth"][-1], np.asarray(render_depth(
        state.task.scene, pos, rot, env.intrinsics, env.cfg.camera.max_range)), atol=1e-6)
    path = save_search_figure(tmp_path / "fusion.png", env, [("array scan", state)], "test")
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 10_000
