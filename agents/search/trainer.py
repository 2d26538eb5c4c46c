"""`rfusion train`: chunks of the jitted DQN loop, with logs, evaluations and checkpoints.

Between chunks of `checkpoint_interval` iterations (the only host round trips) it appends the
chunk's metrics to `metrics.jsonl` and TensorBoard, evaluates the greedy policy on the
evaluation bank, and writes `checkpoint.msgpack` (the whole loop state) atomically. `resume`
continues from that file and gives the same result as an uninterrupted run with the same seed,
because the chunk boundaries are the same. After every chunk `policy.msgpack` holds the latest
policy.

Across hosts (`jax.distributed.initialize`, README) every process runs this same function:
the environment-sharded loop state is gathered from all of them before a checkpoint, a resumed
or initial state is placed back with the live state's shardings, and only process 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from agents.checkpoint import CheckpointError, check_header, read_header, restore, save
from agents.search.dqn import load_policy, make_train, save_policy
from agents.search.rollout import episode_keys, greedy_infos, summary
from envs.scenes import load_bank
from envs.search import SearchEnv
from rfusion_jax.config import Config, config_hash, to_dict
from rfusion_jax.files import repo_path, write_atomic

CHECKPOINT = "checkpoint.msgpack"
POLICY = "policy.msgpack"


def eval_tasks(cfg: Config):
    """The first `eval_episodes` episodes of the evaluation bank (cycling if it has fewer)."""
    bank = load_bank(repo_path(cfg.train.eval_bank))
    scenes, targets = bank.episodes()
    idx = np.arange(cfg.train.eval_episodes) % len(scenes)
    return bank.tasks(scenes[idx], targets[idx])


def run_training(cfg: Config, out_dir: Path, resume: bool = False,
                 on_progress: Callable[[dict], None] | None = None,
                 on_chunk: Callable[[dict], None] | None = None,
                 init_policy: Path | None = None) -> dict:
    """Trains (or resumes) into `out_dir`; returns the final evaluation summary.

    `init_policy` starts a new run from a saved policy's network (online and target) instead
    of a random one: a second stage of training, with its own schedule.
    """
    out_dir = Path(out_dir)
    t = cfg.train
    bank = load_bank(repo_path(t.bank), expect_category="train")
    key = jax.random.PRNGKey(t.seed)
    ckpt = out_dir / CHECKPOINT
    expect = {"kind": "train-state", "config_hash": config_hash(cfg)}
    # Refused before the compile, not after it: a wrong --resume or --out fails at once.
    if resume:
        got, saved = read_header(ckpt)  # read and checked once, restored after the init
        check_header(ckpt, got, expect)
        if got.get("iteration", 0) > t.iterations:
            raise CheckpointError(f"{ckpt}: at iteration {got['iteration']}, beyond "
                                  f"train.iterations={t.iterations}")
    elif ckpt.exists():
        raise FileExistsError(f"{out_dir} already holds a run; pass --resume to continue it "
                              f"or choose another --out")
    programs = programs_for(cfg, bank, on_progress)
    train = programs.train
    carry = programs.init(key)
    header = {**expect, "config": to_dict(cfg)}
    if init_policy is not None and not resume:
        _, network, params, policy_header = load_policy(init_policy)
        shape = lambda n: (n.num_actions, tuple(n.hidden))  # noqa: E731
        if shape(network) != shape(train.network):
            raise CheckpointError(f"{init_policy}: its network (actions, hidden) "
                                  f"{shape(network)} differs from this config's "
                                  f"{shape(train.network)}")
        carry = carry.replace(params=_placed(params, carry.params),
                              target_params=_placed(params, carry.target_params))
        header["init_policy"] = {"path": str(init_policy),
                                 "iteration": policy_header.get("iteration")}
    if resume:
        carry = _placed(restore(ckpt, got, saved, carry, expect=expect)[0], carry)
    writes = jax.process_index() == 0
    if writes:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2) + "\n")
        if resume:
            _drop_metrics_after(out_dir / "metrics.jsonl", int(carry.iteration))
    run, greedy_eval = programs.run, programs.greedy_eval
    evaluation = eval_tasks(cfg)
    eval_keys = episode_keys(jax.random.PRNGKey(t.seed + 1), len(evaluation.tag))
    writer = _tensorboard(out_dir) if writes else None
    done = int(carry.iteration)
    last_eval = None
    while done < t.iterations:
        n = min(t.checkpoint_interval - done % t.checkpoint_interval, t.iterations - done)
        t0 = time.perf_counter()
        carry, m = run(carry, n)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        m["env_steps_per_second"] = n * t.num_envs / (time.perf_counter() - t0)
        done = int(carry.iteration)
        last_eval = summary(jax.tree.map(np.asarray,
                                         greedy_eval(carry.params, eval_keys, evaluation)))
        record = {**m, **{f"eval_{k}": v for k, v in last_eval.items()}}
        state = _on_host(carry)  # a collective across hosts: every process gathers
        if writes:
            with open(out_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps({k: v if not _scalar(v) or np.isfinite(v) else None
                                    for k, v in record.items()}) + "\n")
            if writer is not None:
                for k, v in record.items():
                    if _scalar(v) and np.isfinite(v):
                        writer.add_scalar(k, v, int(m["env_steps"]))
                writer.flush()
            # The latest policy first, then the checkpoint that marks the chunk done: killed
            # between the two, --resume redoes the chunk and rewrites both.
            save_policy(out_dir / POLICY, train.network, state.params, cfg, done,
                        extra={"eval": last_eval, "eval_bank": t.eval_bank,
                               "init_policy": header.get("init_policy")})
            save(ckpt, state, {**header, "iteration": done})
        if on_chunk is not None:
            on_chunk(record)
    return last_eval or {}


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted programs of one training config: `init(key)`, `run(carry, n)` (n static) and
    `greedy_eval(params, keys, tasks)`, with the `make_train` result they come from."""

    train: Callable
    init: Callable
    run: Callable
    greedy_eval: Callable


# [(key, Programs)]: the latest run's, kept for a resume or a rerun
_LAST_PROGRAMS: list = []


def _file_state(path: Path):
    st = Path(path).stat()
    return str(Path(path).resolve()), st.st_mtime_ns, st.st_size


def programs_for(cfg: Config, bank, on_progress=None) -> Programs:
    """The programs of `cfg` on training bank `bank` (reporting to `on_progress`), the same
    objects as the previous call's where the config, the training bank's file on disk and the
    callback are the same: a run and its resume, or a second run, in one process trace and
    compile them once (the jit caches are per function object). Only the latest set is kept."""
    t = cfg.train
    # the evaluation episodes are an argument of `greedy_eval`, not part of any program
    key = (json.dumps(to_dict(cfg), sort_keys=True), _file_state(repo_path(t.bank)),
           jax.device_count(), jax.process_count(), on_progress)  # a callback by identity
    if _LAST_PROGRAMS and _LAST_PROGRAMS[0][0] == key:
        return _LAST_PROGRAMS[0][1]
    # The training episodes (16 MB at configs/smoke.yaml's bank) are an argument of the
    # programs rather than constants folded into them: the same computation, lowered,
    # fingerprinted and cached without them.
    tasks = jax.tree.map(np.asarray, bank.tasks(*bank.episodes()))
    built = lambda tasks: make_train(cfg, tasks, report=on_progress)  # noqa: E731
    train = built(tasks)
    init = jax.jit(lambda key, tasks: built(tasks).init(key))
    run = jax.jit(lambda carry, n, tasks: built(tasks).run(carry, n), static_argnums=1)
    env = SearchEnv(cfg)  # evaluated under the deployed stopping rule, `localize.stop_*`
    # the parameters are an argument, not a constant: one compile serves every chunk
    greedy_eval = jax.jit(lambda params, keys, tasks: greedy_infos(env, train.network, params,
                                                                   keys, tasks))
    made = Programs(train=train, init=lambda key: init(key, tasks),
                    run=lambda carry, n: run(carry, n, tasks), greedy_eval=greedy_eval)
    _LAST_PROGRAMS[:] = [(key, made)]
    return made


def _drop_metrics_after(path: Path, iteration: int) -> None:
    """Removes the rows of chunks after `iteration` from `path`: a run killed between a chunk's
    metrics row and its checkpoint redoes that chunk on --resume, and writes its row again."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = [x for x in lines if json.loads(x)["iteration"] <= iteration]
    if len(kept) < len(lines):
        write_atomic(path, "".join(kept).encode())


def _on_host(tree):
    """`tree` as numpy arrays of the global values; across hosts the environment-sharded leaves
    are gathered from every process (each must call this)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def _placed(tree, like):
    """The host arrays `tree` placed as the live arrays `like` are: with their shardings (on one
    host or, given the same file on every host, across hosts), and uncommitted where they are,
    so that a resumed run traces the same programs as a fresh one (a committed argument adds
    its sharding to the program, which then misses a compilation cache filled before)."""
    def place(x, t):
        x = np.asarray(x, t.dtype)
        if not t.committed:
            return jnp.asarray(x)
        return jax.make_array_from_callback(t.shape, t.sharding, lambda index: x[index])
    return jax.tree.map(place, tree, like)


def _scalar(v) -> bool:
    return isinstance(v, (int, float))


def _tensorboard(out_dir: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # logs still go to metrics.jsonl
        return None
    return SummaryWriter(str(out_dir / "tb"))

