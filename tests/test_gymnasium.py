"""The Gymnasium adapters: Gymnasium's env checker on one search, and the vector env against
Gymnasium's own SyncVectorEnv of single searches under every autoreset mode."""

import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from envs.gymnasium import SearchGymEnv, SearchVectorEnv
from envs.scenes import load_bank
from envs.search import OBS_SIZE
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs/smoke.yaml")
BANK = load_bank(ROOT / "data/train.npz", expect_category="train")


def test_one_search_passes_gymnasiums_env_checker():
    env = SearchGymEnv(CFG, BANK)
    assert env.action_space == gymnasium.spaces.Discrete(75)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # the observation Box is unbounded (the features have no common scale); nothing else
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_vector_env_matches_a_sync_vector_env_of_single_searches(mode):
    """Same seeds and actions: the batched program and Gymnasium's reference vectorization of
    `SearchGymEnv`s return the same observations, rewards, ends and infos, through episode ends
    and the mode's resets; the episode statistics add up."""
    ours = SearchVectorEnv(CFG, BANK, 2, autoreset_mode=mode)
    ref = SyncVectorEnv([lambda: SearchGymEnv(CFG, BANK)] * 2, autoreset_mode=mode)
    assert ours.metadata["autoreset_mode"] == ref.metadata["autoreset_mode"] == mode
    assert ours.action_space == ref.action_space
    assert ours.single_observation_space == ref.single_observation_space
    obs, info = ours.reset(seed=7)
    obs_ref, info_ref = ref.reset(seed=7)
    assert type(obs) is np.ndarray and obs.shape == (2, OBS_SIZE) and obs.dtype == np.float32
    assert data_equivalence(obs, obs_ref) and info == info_ref == {}
    rng = np.random.default_rng(0)
    rewards, steps, ended = np.zeros(2), np.zeros(2, int), 0
    restarted = np.zeros(2, bool)
    for _ in range(12):
        actions = rng.integers(0, 75, 2)
        out, out_ref = ours.step(actions), ref.step(actions)
        for name, a, b in zip(("obs", "reward", "terminated", "truncated", "info"), out, out_ref):
            assert data_equivalence(a, b), (name, a, b)
        obs, reward, terminated, truncated, info = out
        assert not truncated.any()
        rewards, steps = rewards + reward, steps + 1
        if mode == AutoresetMode.NEXT_STEP:  # a restarted environment took no step
            steps[restarted] -= 1
            restarted = terminated.copy()
        else:
            restarted = np.zeros(2, bool)
        if terminated.any():
            ended += terminated.sum()
            stats = info["final_info"] if mode == AutoresetMode.SAME_STEP else info
            assert np.array_equal(stats["_episode"], terminated)
            episode = stats["episode"]
            np.testing.assert_allclose(episode["r"][terminated], rewards[terminated])
            np.testing.assert_array_equal(episode["l"][terminated], steps[terminated])
            assert np.all(episode["error"][terminated] > 0)
            assert np.all(episode["travelled"][terminated] > 0)
            rewards[terminated], steps[terminated] = 0.0, 0
            if mode == AutoresetMode.DISABLED:
                with pytest.raises(ValueError, match=r"environments \[.*\] ended"):
                    ours.step(actions)
                mask = terminated.copy()
                obs, info = ours.reset(options={"reset_mask": mask})
                obs_ref, _ = ref.reset(options={"reset_mask": mask.copy()})
                assert data_equivalence(obs, obs_ref) and info == {}
    assert ended >= 2  # each environment went through at least one end and reset


def test_bad_input_is_refused_naming_it():
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        SearchVectorEnv(CFG, BANK, 0)
    with pytest.raises(ValueError, match="autoreset_mode must be one of .* got 'later'"):
        SearchVectorEnv(CFG, BANK, 2, autoreset_mode="later")
    envs = SearchVectorEnv(CFG, BANK, 2)
    with pytest.raises(RuntimeError, match="before the first reset"):
        envs.step(np.zeros(2, int))
    with pytest.raises(ValueError, match=r"reset_mask'\] must be all True on the first reset"):
        envs.reset(options={"reset_mask": np.array([True, False])})
    envs.reset(seed=0)
    for bad in (np.array([0, 75]), np.array([-1, 0]), np.zeros(3, int), np.zeros(2)):
        with pytest.raises(ValueError, match=r"actions must be 2 integers in \[0, 75\), got"):
            envs.step(bad)
    with pytest.raises(ValueError, match=r"reset_mask'\] must be a \(2,\) bool numpy array"):
        envs.reset(options={"reset_mask": np.array([1, 0])})
    one = SearchGymEnv(CFG, BANK)
    one.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 75\), got 75"):
        one.step(75)
