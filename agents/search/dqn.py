"""DQN over thousands of parallel search episodes, in one jitted `lax.scan` (§4.2, §6.3).

    train = make_train(cfg, tasks)       # tasks: every training episode, a batched `Task`
    out = jax.jit(train)(key)            # or jax.vmap(train)(keys) over seeds, and over
                                         # hyper-parameters through `train(key, hparams)`

One iteration steps every environment once with an ε-greedy action (auto-resetting finished
episodes onto a random training episode), writes the transitions to a ring buffer in device
memory, and takes `updates_per_iteration` Adam steps on the Huber TD loss against a target
network copied every `target_update_interval` iterations (double DQN by default). Metrics are
reduced to scalars inside the scan; `jax.debug.callback` reports progress every `log_interval`
iterations. For checkpoints the loop also runs in chunks: `init(key, hparams)` then
`run(carry, n)`, which composes exactly (`run(run(c, a), b)` equals `run(c, a + b)`).

The reward is recomputed from the environment's `info` with the traced weights of `hparams`
(`episode_reward`, §4.2), so that ζ, β, η can be swept under `vmap` with one compile.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs.search import OBS_SIZE, SearchEnv, SearchState, Task, auto_reset, resets_per_step
from rfusion_jax.config import Config, config_value
from rfusion_jax.reward import episode_reward
from rfusion_jax.types import pytree_dataclass


class QNetwork(nn.Module):
    """An MLP from the RF-visual observation to one Q-value per grid action (§4.2)."""

    num_actions: int
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_actions)(x)


@pytree_dataclass
class HParams:
    """Hyper-parameters that may be traced, hence swept with `vmap` in one compile."""

    learning_rate: jax.Array
    zeta: jax.Array
    beta: jax.Array
    eta: jax.Array
    eps_end: jax.Array

    @classmethod
    def from_config(cls, cfg: Config) -> HParams:
        """The config's values of the `HPARAM_KEYS`, as float32 scalars."""
        return cls(**{name: jnp.float32(config_value(cfg, key))
                      for name, key in HPARAM_KEYS.items()})


# Each HParams field and the config key it is read from (`rfusion sweep` traces these keys).
HPARAM_KEYS = {"learning_rate": "train.learning_rate", "zeta": "reward.zeta",
               "beta": "reward.beta", "eta": "reward.eta", "eps_end": "train.eps_end"}


@pytree_dataclass
class Replay:
    """A ring buffer of transitions in device memory."""

    obs: jax.Array       # (C, OBS_SIZE)
    action: jax.Array    # (C,) int32
    reward: jax.Array    # (C,)
    next_obs: jax.Array  # (C, OBS_SIZE)
    done: jax.Array      # (C,) bool: no bootstrap past this transition
    ptr: jax.Array       # () int32 next slot to write
    size: jax.Array      # () int32 filled slots


def replay_init(capacity: int) -> Replay:
    return Replay(obs=jnp.zeros((capacity, OBS_SIZE)), action=jnp.zeros(capacity, jnp.int32),
                  reward=jnp.zeros(capacity), next_obs=jnp.zeros((capacity, OBS_SIZE)),
                  done=jnp.zeros(capacity, bool), ptr=jnp.zeros((), jnp.int32),
                  size=jnp.zeros((), jnp.int32))


def replay_add(buf: Replay, obs, action, reward, next_obs, done, keep) -> Replay:
    """Writes the transitions of a batch of B (<= capacity) that `keep` (B,) selects, in order,
    at the ring's pointer."""
    capacity = buf.obs.shape[0]
    offset = jnp.cumsum(keep) - 1
    idx = jnp.where(keep, (buf.ptr + offset) % capacity, capacity)  # out of range: dropped
    write = lambda old, new: old.at[idx].set(new, mode="drop")
    n = jnp.sum(keep, dtype=jnp.int32)
    return buf.replace(obs=write(buf.obs, obs), action=write(buf.action, action),
                       reward=write(buf.reward, reward), next_obs=write(buf.next_obs, next_obs),
                       done=write(buf.done, done), ptr=(buf.ptr + n) % capacity,
                       size=jnp.minimum(buf.size + n, capacity))


def replay_sample(key: jax.Array, buf: Replay, batch: int):
    idx = jax.random.randint(key, (batch,), 0, jnp.maximum(buf.size, 1))
    return buf.obs[idx], buf.action[idx], buf.reward[idx], buf.next_obs[idx], buf.done[idx]


@pytree_dataclass
class TrainCarry:
    """Everything the loop carries: resuming from it continues the run exactly."""

    params: Any
    target_params: Any
    opt_state: Any
    replay: Replay
    env_state: SearchState
    obs: jax.Array           # (num_envs, OBS_SIZE)
    key: jax.Array
    iteration: jax.Array     # () int32
    hparams: HParams


def epsilon(cfg: Config, iteration: jax.Array, eps_end: jax.Array) -> jax.Array:
    """Linear decay from eps_start to eps_end over eps_decay_fraction of the iterations."""
    t = cfg.train
    frac = jnp.clip(iteration / (t.eps_decay_fraction * t.iterations), 0.0, 1.0)
    return t.eps_start + frac * (eps_end - t.eps_start)


def td_loss(params, target_params, network: QNetwork, batch, gamma: float, double: bool):
    """Huber loss of Q(s, a) against r + γ (1 - done) Q_target(s', a*), a* by the online net
    (double DQN) or the target net."""
    obs, action, reward, next_obs, done = batch
    q = network.apply(params, obs)
    q_sa = jnp.take_along_axis(q, action[:, None], axis=1)[:, 0]
    q_next_target = network.apply(target_params, next_obs)
    a_star = jnp.argmax(network.apply(params, next_obs) if double else q_next_target, axis=1)
    q_next = jnp.take_along_axis(q_next_target, a_star[:, None], axis=1)[:, 0]
    target = jax.lax.stop_gradient(reward + gamma * (1.0 - done) * q_next)
    return jnp.mean(optax.huber_loss(q_sa, target))


def env_sharding(num_envs: int) -> Callable[[Any], Any]:
    """A constraint that splits every per-environment array across all local devices along its
    leading (environment) axis; the network and the replay buffer stay replicated, so XLA
    inserts the gathers the updates need. The identity on one device.

    Across hosts, call `jax.distributed.initialize()` first (README): `jax.devices()` then
    lists every host's devices and the same program runs on all of them.
    """
    devices = jax.devices()
    if len(devices) == 1:
        return lambda tree: tree
    if num_envs % len(devices):
        raise ValueError(f"train.num_envs={num_envs} must be a multiple of the "
                         f"{len(devices)} devices to shard environments across them")
    mesh = jax.sharding.Mesh(devices, ("envs",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("envs"))

    def constrain(tree):
        return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding)
                            if x.ndim and x.shape[0] == num_envs else x, tree)
    return constrain


def training_config(cfg: Config) -> Config:
    """`cfg` with the training episodes' stopping rule (`train.stop_tol`,
    `train.stop_consecutive`) in place of the deployed one (`localize`, §8.2).

    A stricter rule in training keeps episodes going past the point where the deployed rule
    would stop, so the policy learns moves that keep buying aperture; deployed under the looser
    rule it stops sooner (checkpoints/README.md).
    """
    t = cfg.train
    return dataclasses.replace(cfg, localize=dataclasses.replace(
        cfg.localize, stop_tol=t.stop_tol, stop_consecutive=t.stop_consecutive))


def optimizer(cfg: Config, hp: HParams) -> optax.GradientTransformation:
    """Adam at `hp.learning_rate`, cosine-decayed to `train.final_lr_fraction` of it over the
    run's iterations x updates_per_iteration gradient steps (constant when the fraction is 1)."""
    t = cfg.train
    if t.final_lr_fraction == 1.0:
        return optax.adam(hp.learning_rate)
    return optax.adam(optax.cosine_decay_schedule(
        hp.learning_rate, t.iterations * t.updates_per_iteration, t.final_lr_fraction))


def make_train(cfg: Config, tasks: Task, env: SearchEnv | None = None,
               report: Callable[[dict], None] | None = None, shard_envs: bool = True):
    """Builds `train(key, hparams=None) -> (carry, metrics)` plus `init` and `run` for chunks.

    Args:
      cfg: the static config (train section: sizes, schedule; env, rf, fusion ...).
      tasks: every training episode as one `Task` with a leading axis (`Bank.tasks`); each
        reset draws one uniformly.
      env: the environment (default `SearchEnv(training_config(cfg))`: the training
        episodes stop under `train.stop_*`).
      report: host callback given the metrics dict every `log_interval` iterations.
      shard_envs: split the environments across the devices (`env_sharding`); off when the
        caller shards another axis, e.g. `rfusion sweep` the runs of a vmapped sweep.

    The returned `train` has attributes `init(key, hparams)` and `run(carry, n)`.
    """
    env = env or SearchEnv(training_config(cfg))
    t = cfg.train
    network = QNetwork(env.num_actions, tuple(t.hidden))
    shard = env_sharding(t.num_envs) if shard_envs else (lambda tree: tree)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    num_resets = resets_per_step(t.reset_fraction, t.num_envs)
    env_step = auto_reset(env)

    def pick_tasks(key, n):
        idx = jax.random.randint(key, (n,), 0, n_tasks)
        return jax.tree.map(lambda x: x[idx], tasks)

    def init(key, hparams: HParams | None = None) -> TrainCarry:
        hp = HParams.from_config(cfg) if hparams is None else hparams
        k_net, k_tasks, k_reset, k_loop = jax.random.split(key, 4)
        params = network.init(k_net, jnp.zeros((1, OBS_SIZE)))
        env_state, obs = shard(jax.vmap(env.reset)(jax.random.split(k_reset, t.num_envs),
                                                   pick_tasks(k_tasks, t.num_envs)))
        return TrainCarry(params=params, target_params=params,
                          opt_state=optimizer(cfg, hp).init(params),
                          replay=replay_init(t.buffer_size),
                          env_state=env_state, obs=obs, key=k_loop,
                          iteration=jnp.zeros((), jnp.int32), hparams=hp)

    def iteration(c: TrainCarry, _):
        hp = c.hparams
        key, k_act, k_eps, k_tasks, k_env, k_upd = jax.random.split(c.key, 6)
        # Act: ε-greedy over the 75 grid moves.
        q = network.apply(c.params, c.obs)
        eps = epsilon(cfg, c.iteration, hp.eps_end)
        explore = jax.random.uniform(k_eps, (t.num_envs,)) < eps
        random_a = jax.random.randint(k_act, (t.num_envs,), 0, env.num_actions)
        action = jnp.where(explore, random_a, jnp.argmax(q, axis=1)).astype(jnp.int32)
        env_state, next_obs, _, done, info, live = shard(env_step(
            k_env, c.env_state, action, pick_tasks(k_tasks, num_resets)))
        reward = jnp.where(done, episode_reward(info["success"], info["travelled"],
                                                info["vantage_points"], hp.zeta, hp.beta,
                                                hp.eta), 0.0)
        # The bootstrap target needs the pre-reset observation only when not done; an
        # environment waiting for a fresh start took no step, so it adds no transition.
        replay = replay_add(c.replay, c.obs, action, reward, next_obs, done, live)

        # Learn.
        opt = optimizer(cfg, hp)
        learn = replay.size >= t.min_buffer

        def update(carry, k):
            params, opt_state = carry
            batch = replay_sample(k, replay, t.batch_size)
            loss, grads = jax.value_and_grad(td_loss)(params, c.target_params, network, batch,
                                                      t.gamma, t.double_dqn)
            updates, new_opt = opt.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(learn, a, b), new, old)
            return (keep(new_params, params), keep(new_opt, opt_state)), loss

        (params, opt_state), losses = jax.lax.scan(
            update, (c.params, c.opt_state), jax.random.split(k_upd, t.updates_per_iteration))
        it = c.iteration + 1
        target_params = jax.tree.map(
            lambda p, tp: jnp.where(it % t.target_update_interval == 0, p, tp), params,
            c.target_params)

        n_done = jnp.sum(done)
        metrics = {"iteration": it, "env_steps": it * t.num_envs, "epsilon": eps,
                   "loss": jnp.where(learn, jnp.mean(losses), jnp.nan),
                   "episodes": n_done, "waiting_fraction": jnp.mean(~live),
                   "return_sum": jnp.sum(jnp.where(done, reward, 0.0)),
                   "success_sum": jnp.sum(done & info["success"]),
                   "error_sum": jnp.sum(jnp.where(done, info["error"], 0.0)),
                   "travel_sum": jnp.sum(jnp.where(done, info["travelled"], 0.0)),
                   "vantage_sum": jnp.sum(jnp.where(done, info["vantage_points"], 0))}
        if report is not None:
            jax.lax.cond(it % t.log_interval == 0,
                         lambda m: jax.debug.callback(report, m), lambda m: None, metrics)
        new = TrainCarry(params=params, target_params=target_params, opt_state=opt_state,
                         replay=replay, env_state=env_state, obs=next_obs, key=key,
                         iteration=it, hparams=hp)
        return new, metrics

    def run(carry: TrainCarry, n: int):
        """`n` (static) more iterations; metrics summed over them (losses averaged)."""
        carry, m = jax.lax.scan(iteration, carry, None, length=n)
        return carry, summarize(m)

    def train(key, hparams: HParams | None = None):
        return run(init(key, hparams), t.iterations)

    train.init, train.run, train.network, train.env = init, run, network, env
    return train


def summarize(m: dict) -> dict:
    """Per-chunk scalars from the per-iteration metrics of a scan (leading axis)."""
    episodes = jnp.maximum(jnp.sum(m["episodes"]), 1)
    loss = m["loss"]
    return {"iteration": m["iteration"][-1], "env_steps": m["env_steps"][-1],
            "epsilon": m["epsilon"][-1],
            "loss": jnp.nanmean(jnp.where(jnp.isfinite(loss), loss, jnp.nan)),
            "episodes": jnp.sum(m["episodes"]),
            "waiting_fraction": jnp.mean(m["waiting_fraction"]),
            "mean_return": jnp.sum(m["return_sum"]) / episodes,
            "success_rate": jnp.sum(m["success_sum"]) / episodes,
            "mean_error": jnp.sum(m["error_sum"]) / episodes,
            "mean_travel": jnp.sum(m["travel_sum"]) / episodes,
            "mean_vantage_points": jnp.sum(m["vantage_sum"]) / episodes}


def greedy_policy(network: QNetwork, params) -> Callable[[jax.Array], jax.Array]:
    """obs (OBS_SIZE,) -> the greedy grid action, for evaluation and the robot."""
    return lambda obs: jnp.argmax(network.apply(params, obs[None])[0]).astype(jnp.int32)


POLICY_KIND = "dqn-policy"
# The config sections a policy depends on: the environment it was trained in and its training
# run. Grasping, retrieval, scene generation and the robot come from the config in use, so a
# change to them never makes a saved policy unloadable.
POLICY_SECTIONS = ("workspace", "wrist", "rf", "camera", "fusion", "features", "localize",
                   "reward", "env", "train")
POLICY_FORMAT = 2  # 2: the header's config holds POLICY_SECTIONS only; 1: the whole config
POLICY_FORMATS = (1, 2)


def save_policy(path, network: QNetwork, params, cfg: Config, iteration: int,
                extra: dict | None = None):
    """The greedy policy as a checkpoint: the network's parameters, its shape and the
    `POLICY_SECTIONS` of the config it was trained with (the environment must be built from
    them)."""
    from agents.checkpoint import save
    from rfusion_jax.config import config_hash, to_dict
    config = {k: v for k, v in to_dict(cfg).items() if k in POLICY_SECTIONS}
    header = {"kind": POLICY_KIND, "policy_format": POLICY_FORMAT, "obs_size": OBS_SIZE,
              "num_actions": network.num_actions, "hidden": list(network.hidden),
              "config": config, "config_hash": config_hash(cfg), "iteration": int(iteration),
              **(extra or {})}
    return save(path, {"params": params}, header)


def policy_config(path) -> Config:
    """The config a saved policy was trained with, from its header alone (no network built):
    its `POLICY_SECTIONS`, other sections at their defaults, in either format. Raises
    `CheckpointError` naming the field for another kind of file, an unknown format or a config
    that does not parse."""
    from agents.checkpoint import read_header
    return _header_config(read_header(path)[0], path)


def _header_config(header: dict, path) -> Config:
    """`policy_config` of an already read header."""
    from agents.checkpoint import CheckpointError
    from rfusion_jax.config import ConfigError, config_from_dict
    if header.get("kind") != POLICY_KIND:
        raise CheckpointError(f"{path}: header field 'kind' is {header.get('kind')!r}, "
                              f"expected {POLICY_KIND!r}")
    version = header.get("policy_format", 1)  # files without the field predate it
    if version not in POLICY_FORMATS:
        raise CheckpointError(f"{path}: header field 'policy_format' is {version!r}; this "
                              f"version reads {list(POLICY_FORMATS)} (a newer rfusion-jax "
                              f"wrote it?)")
    try:
        return config_from_dict({k: v for k, v in header["config"].items()
                                 if k in POLICY_SECTIONS})
    except (KeyError, AttributeError, ConfigError) as e:
        raise CheckpointError(f"{path}: header field 'config' is not a valid config ({e})")


def load_policy(path, obs_size: int = OBS_SIZE):
    """(cfg, network, params, header) of a saved policy (`policy_config`); refuses one trained
    for another observation size or action set, naming the field."""
    from agents.checkpoint import read_header, restore
    header, state = read_header(path)
    cfg = _header_config(header, path)
    env_actions = int(jnp.prod(jnp.array(cfg.env.grid_shape)))
    network = QNetwork(env_actions, tuple(header.get("hidden", ())))
    template = {"params": network.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_size)))}
    tree, header = restore(path, header, state, template,
                           expect={"obs_size": obs_size, "num_actions": env_actions})
    return cfg, network, tree["params"], header
