"""Gymnasium adapters over `SearchEnv`, for RL libraries that speak Gymnasium's API.

    envs = SearchVectorEnv(load_config("configs/default.yaml"), load_bank("data/train.npz"), 64)
    obs, info = envs.reset(seed=0)           # obs: (64, OBS_SIZE) float32 numpy
    obs, reward, terminated, truncated, info = envs.step(actions)   # actions: (64,) in [0, 75)

`SearchVectorEnv` is a `gymnasium.vector.VectorEnv` of `num_envs` searches that one jitted,
vmapped program steps and resets together; `SearchGymEnv` is one search as a `gymnasium.Env`
(the same program with one environment). Every reset draws its task uniformly from the bank's
episodes (`Bank.episodes`: every active slot of a training scene, the designated target of an
evaluation scene), with a fresh start pose and noise.

An episode ends (`terminated`) when the stopping rule fires or the vantage-point slots run out;
both pay the episode reward (§4.2), the only nonzero reward, and the observation carries the
fraction of slots used, so `truncated` is always False. On the step that ends an episode, `info`
holds its statistics in Gymnasium's vector layout (`info["episode"]` with `r` return, `l`
length in steps, `error` (m), `travelled` (m), `success`; a `_`-prefixed mask beside each key
marks the environments that have them), and in `final_info` with `final_obs` under the
same-step autoreset. Autoreset follows `gymnasium.vector.AutoresetMode` (`metadata
["autoreset_mode"]`): NEXT_STEP (the default: the step after an episode ends resets that
environment, returning its first observation, reward 0 and no action taken), SAME_STEP (the
ending step resets it at once) or DISABLED (reset it with `reset(options={"reset_mask": m})`).

Randomness: `reset(seed=s)` gives environment i the key of seed s + i, as
`gymnasium.vector.SyncVectorEnv` seeds its environment i; every reset or step of an environment
advances its own key, so environment i of a `SearchVectorEnv` behaves as a `SearchGymEnv` reset
with seed s + i, and a reset without a seed continues the keys (the first one draws them from
`np_random`).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs.search import OBS_SIZE, SearchEnv, Task
from rfusion_jax.config import Config


def _where(mask: jax.Array, new, old):
    """`new` where `mask` (B,) is set, else `old`, leaf by leaf over a batch axis."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (b.ndim - 1)), a, b), new, old)


@functools.partial(jax.jit, static_argnums=0)
def _advance(cfg: Config, tasks: Task, same_step, keys, states, actions, step_mask, reset_mask):
    """One call of the batched program: environments in `step_mask` take their action, then
    those in `reset_mask` (and, with `same_step`, those whose episode just ended) restart on a
    task drawn from `tasks`. A step and a restart each advance the environment's key, in that
    order, as separate `SearchGymEnv.step` and `reset` calls would. Returns (keys, states, step
    obs, obs after the restarts, reward, done, error, travelled, success)."""
    env = SearchEnv(cfg)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    split = jax.vmap(lambda k: jax.random.split(k, 3))

    def start(key):
        k_task, k_reset = jax.random.split(key)
        pick = jax.random.randint(k_task, (), 0, n_tasks)
        return env.reset(k_reset, jax.tree.map(lambda x: x[pick], tasks))

    k_step = split(keys)
    stepped, obs, reward, done, info = jax.vmap(env.step)(k_step[:, 1], states, actions)
    done = done & step_mask
    reset_mask = reset_mask | (done & same_step)
    states = _where(step_mask, stepped, states)
    keys = _where(step_mask, k_step[:, 0], keys)
    k_start = split(keys)

    def restart(operand):
        return _where(reset_mask, jax.vmap(start)(k_start[:, 2]), operand)

    states, next_obs = jax.lax.cond(jnp.any(reset_mask), restart, lambda x: x, (states, obs))
    keys = _where(reset_mask, k_start[:, 0], keys)
    return (keys, states, obs, next_obs, reward, done, info["error"], info["travelled"],
            info["success"])


def _seed_keys(seed: int, n: int) -> np.ndarray:
    """(n, 2) uint32 keys of seeds seed, seed + 1, ... (their high and low 32-bit words)."""
    seeds = np.array([(seed + i) % 2**64 for i in range(n)], np.uint64)
    return np.stack([seeds >> np.uint64(32), seeds & np.uint64(0xFFFFFFFF)], -1).astype(np.uint32)


class SearchVectorEnv(VectorEnv):
    """`num_envs` searches of `SearchEnv(cfg)` on tasks drawn from `bank` (see the module
    docstring)."""

    def __init__(self, cfg: Config, bank, num_envs: int,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            modes = [m.value for m in AutoresetMode]
            raise ValueError(f"autoreset_mode must be one of {modes}, "
                             f"got {autoreset_mode!r}") from None
        scenes, targets = bank.episodes()
        if len(scenes) == 0:
            raise ValueError(f"bank {bank.category!r} has no episodes")
        self.cfg = cfg
        self.num_envs = int(num_envs)
        self.metadata = {"autoreset_mode": mode}
        self.num_actions = SearchEnv(cfg).num_actions
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
        self.single_action_space = spaces.Discrete(self.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._tasks = bank.tasks(scenes, targets)
        self._keys = None      # (B, 2) uint32 on the device, after the first reset
        self._states = None    # the batched SearchState
        self._ended = np.zeros(self.num_envs, bool)   # episodes over, not yet reset
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, np.int64)

    def _run(self, keys, actions, step_mask, reset_mask):
        if self._states is None:  # only shapes matter: every environment restarts
            env, task = SearchEnv(self.cfg), jax.tree.map(lambda x: x[0], self._tasks)
            blank = jax.eval_shape(jax.vmap(lambda k: env.reset(k, task)[0]), keys)
            self._states = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), blank)
        same_step = self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        self._keys, self._states, *out = _advance(
            self.cfg, self._tasks, same_step, keys, self._states, jnp.asarray(actions, jnp.int32),
            jnp.asarray(step_mask), jnp.asarray(reset_mask))
        return [np.array(x) for x in jax.device_get(out)]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Restarts every environment, or those of `options["reset_mask"]` ((num_envs,) bool);
        `(obs, {})`."""
        super().reset(seed=seed)
        mask = np.ones(self.num_envs, bool)
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ \
                    or mask.shape != (self.num_envs,) or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a ({self.num_envs},) bool numpy "
                                 f"array with a True entry, got {mask!r}")
            if self._states is None and not mask.all():
                raise ValueError(f"options['reset_mask'] must be all True on the first reset, "
                                 f"got {mask!r}")
        if seed is not None:
            keys = _seed_keys(seed, self.num_envs)
            if self._keys is not None:
                keys = np.where(mask[:, None], keys, np.asarray(self._keys))
        elif self._keys is None:
            keys = _seed_keys(int(self.np_random.integers(2**63)), self.num_envs)
        else:
            keys = self._keys
        _, obs, *_ = self._run(keys, np.zeros(self.num_envs), np.zeros(self.num_envs, bool),
                               mask)
        self._ended &= ~mask
        self._returns[mask] = 0.0
        self._lengths[mask] = 0
        return obs, {}

    def step(self, actions):
        """`(obs, reward, terminated, truncated, info)`, each batched (see the module docstring)."""
        if self._states is None:
            raise RuntimeError("step() before the first reset()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not np.issubdtype(actions.dtype, np.integer) \
                or actions.min() < 0 or actions.max() >= self.num_actions:
            raise ValueError(f"actions must be {self.num_envs} integers in "
                             f"[0, {self.num_actions}), got {actions!r}")
        mode = self.metadata["autoreset_mode"]
        if mode == AutoresetMode.DISABLED and self._ended.any():
            raise ValueError(f"environments {np.flatnonzero(self._ended).tolist()} ended their "
                             f"episodes; reset them first (autoreset_mode is Disabled: "
                             f"reset(options={{'reset_mask': ...}}))")
        restart = self._ended if mode == AutoresetMode.NEXT_STEP else np.zeros_like(self._ended)
        step_obs, obs, reward, done, error, travelled, success = self._run(
            self._keys, actions, ~restart, restart)
        reward = reward.astype(np.float64)  # 0 for a restarted environment: it took no step
        self._returns[restart], self._lengths[restart] = 0.0, 0
        self._returns[~restart] += reward[~restart]
        self._lengths[~restart] += 1
        info = {}
        if done.any():
            episode = {}
            for key, value, dtype in (("r", self._returns, np.float64),
                                      ("l", self._lengths, np.int64),
                                      ("error", error, np.float64),
                                      ("travelled", travelled, np.float64),
                                      ("success", success, np.bool_)):
                episode[key] = np.where(done, value, 0).astype(dtype)
                episode[f"_{key}"] = done.copy()
            if mode == AutoresetMode.SAME_STEP:
                final_obs = np.full(self.num_envs, None, object)
                for i in np.flatnonzero(done):
                    final_obs[i] = step_obs[i]
                info = {"final_obs": final_obs, "_final_obs": done.copy(),
                        "final_info": {"episode": episode, "_episode": done.copy()},
                        "_final_info": done.copy()}
                self._returns[done], self._lengths[done] = 0.0, 0
            else:
                info = {"episode": episode, "_episode": done.copy()}
        self._ended = done if mode != AutoresetMode.SAME_STEP else np.zeros_like(done)
        return obs, reward, done, np.zeros(self.num_envs, bool), info


class SearchGymEnv(gymnasium.Env):
    """One search as a `gymnasium.Env`: a `SearchVectorEnv` of one environment without
    autoreset; `info` holds `episode` (r, l, error, travelled, success) on the last step."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: Config, bank):
        self._vec = SearchVectorEnv(cfg, bank, 1, AutoresetMode.DISABLED)
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None and not self._started:
            seed = int(self.np_random.integers(2**63))
        self._started = True
        obs, _ = self._vec.reset(seed=seed)
        return obs[0], {}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {self._vec.num_actions}), "
                             f"got {action!r}")
        obs, reward, terminated, truncated, info = self._vec.step(np.asarray([action]))
        episode = info.get("episode", {})
        return (obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                {"episode": {k: v[0].item() for k, v in episode.items() if k[0] != "_"}}
                if episode else {})
