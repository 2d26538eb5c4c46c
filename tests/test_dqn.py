"""The DQN pieces against plain references, the jitted loop end to end, checkpoints, resume."""

import collections
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import CheckpointError, load, read_header, save
from agents.search.dqn import (
    POLICY_FORMAT,
    POLICY_SECTIONS,
    HParams,
    QNetwork,
    epsilon,
    load_policy,
    optimizer,
    replay_add,
    replay_init,
    replay_sample,
    save_policy,
    td_loss,
)
from envs.search import OBS_SIZE
from rfusion_jax.config import load_config, to_dict

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs/smoke.yaml", ["train.log_interval=5"])
DEFAULTS = load_config(ROOT / "configs/default.yaml")


def test_replay_is_a_ring_buffer():
    buf = replay_init(5)
    ref = collections.deque(maxlen=5)
    rng = np.random.default_rng(0)
    written = 0
    for step in range(5):
        n = 3
        obs = rng.normal(size=(n, OBS_SIZE)).astype(np.float32)
        act = rng.integers(0, 75, n)
        keep = rng.uniform(size=n) < 0.7  # waiting environments add nothing
        buf = replay_add(buf, obs, act, np.full(n, step, np.float32), obs + 1, np.zeros(n, bool),
                         keep)
        ref.extend(zip(obs[keep], act[keep]))
        written += int(keep.sum())
    assert int(buf.size) == min(written, 5) and int(buf.ptr) == written % 5
    stored = {(tuple(np.round(o, 5)), int(a)) for o, a in zip(np.asarray(buf.obs),
                                                                np.asarray(buf.action))}
    assert stored == {(tuple(np.round(o, 5)), int(a)) for o, a in ref}
    obs, act, rew, nxt, done = replay_sample(jax.random.PRNGKey(0), buf, 64)
    assert obs.shape == (64, OBS_SIZE) and np.all(np.isin(np.asarray(act), np.asarray(buf.action)))


@pytest.mark.parametrize("double", [True, False])
def test_td_loss_matches_a_numpy_reference(double):
    net = QNetwork(7, (16,))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    params = net.init(k1, jnp.zeros((1, OBS_SIZE)))
    target = net.init(k2, jnp.zeros((1, OBS_SIZE)))
    rng = np.random.default_rng(1)
    obs, nxt = (rng.normal(size=(32, OBS_SIZE)).astype(np.float32) for _ in range(2))
    act = rng.integers(0, 7, 32)
    rew = rng.normal(size=32).astype(np.float32)
    done = rng.random(32) < 0.3
    got = float(td_loss(params, target, net, (obs, act, rew, nxt, done), 0.9, double))
    q = np.asarray(net.apply(params, obs), np.float64)
    qn_t = np.asarray(net.apply(target, nxt), np.float64)
    a_star = np.argmax(np.asarray(net.apply(params, nxt)) if double else qn_t, axis=1)
    y = rew + 0.9 * (1 - done) * qn_t[np.arange(32), a_star]
    err = q[np.arange(32), act] - y
    huber = np.where(np.abs(err) <= 1, 0.5 * err**2, np.abs(err) - 0.5)
    assert got == pytest.approx(huber.mean(), rel=1e-5)


def test_epsilon_decays_linearly_then_holds():
    t = CFG.train
    horizon = t.eps_decay_fraction * t.iterations
    for it in (0, horizon / 2, horizon, 2 * horizon):
        expect = t.eps_start + min(it / horizon, 1) * (t.eps_end - t.eps_start)
        assert float(epsilon(CFG, jnp.float32(it), jnp.float32(t.eps_end))) == pytest.approx(
            expect, abs=1e-6)


@pytest.mark.parametrize("final", [1.0, 0.1, 0.0])
def test_learning_rate_follows_the_cosine_decay_of_a_numpy_reference(final):
    # Adam's step on a constant gradient is the learning rate itself (m / sqrt(v) = 1 after
    # bias correction), so each step's size is the schedule's value at that step.
    cfg = load_config(ROOT / "configs/smoke.yaml", ["train.iterations=6",
                                                     "train.updates_per_iteration=2",
                                                     f"train.final_lr_fraction={final}"])
    hp = HParams.from_config(cfg)
    opt = optimizer(cfg, hp)
    params = {"w": jnp.zeros(3)}
    state = opt.init(params)
    horizon = cfg.train.iterations * cfg.train.updates_per_iteration
    for step in range(horizon + 2):
        updates, state = opt.update({"w": jnp.ones(3)}, state, params)
        cosine = 0.5 * (1 + np.cos(np.pi * min(step, horizon) / horizon))
        expect = cfg.train.learning_rate * (final + (1 - final) * cosine if final < 1 else 1.0)
        np.testing.assert_allclose(-np.asarray(updates["w"]), expect, rtol=1e-4)


def test_checkpoints_round_trip_and_refuse_bad_files(tmp_path):
    tree = {"a": jnp.arange(6.0).reshape(2, 3), "b": {"c": jnp.ones(4, jnp.int32)}}
    path = save(tmp_path / "x.msgpack", tree, {"kind": "test", "step": 3})
    back, header = load(path, tree, expect={"kind": "test"})
    np.testing.assert_array_equal(np.asarray(back["a"]), np.asarray(tree["a"]))
    assert header["step"] == 3 and not list(tmp_path.glob(".*tmp"))
    with pytest.raises(CheckpointError, match="'kind'"):
        load(path, tree, expect={"kind": "other"})
    with pytest.raises(CheckpointError, match="shape"):
        load(path, {"a": jnp.zeros((3, 2)), "b": {"c": jnp.ones(4, jnp.int32)}})
    with pytest.raises(CheckpointError, match="missing"):
        load(path, {"a": tree["a"]} | {"b": {"c": tree["b"]["c"], "d": jnp.zeros(1)}})
    blob = path.read_bytes()
    (tmp_path / "cut.msgpack").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        read_header(tmp_path / "cut.msgpack")
    (tmp_path / "junk.msgpack").write_bytes(b"\x00not msgpack at all")
    with pytest.raises(CheckpointError):
        read_header(tmp_path / "junk.msgpack")
    with pytest.raises(CheckpointError, match="no such"):
        read_header(tmp_path / "missing.msgpack")


def test_policy_files_round_trip_and_refuse_other_observation_sizes(tmp_path):
    net = QNetwork(75, tuple(CFG.train.hidden))
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE)))
    path = save_policy(tmp_path / "p.msgpack", net, params, CFG, 7)
    cfg, net2, params2, header = load_policy(path)
    assert header["iteration"] == 7 and header["policy_format"] == POLICY_FORMAT
    assert set(header["config"]) == set(POLICY_SECTIONS)
    for section in to_dict(CFG):  # the search sections as trained, the others at defaults
        expect = CFG if section in POLICY_SECTIONS else DEFAULTS
        assert getattr(cfg, section) == getattr(expect, section), section
    x = jnp.ones((1, OBS_SIZE))
    np.testing.assert_allclose(np.asarray(net2.apply(params2, x)), np.asarray(net.apply(params, x)))
    with pytest.raises(CheckpointError, match="obs_size"):
        load_policy(path, obs_size=OBS_SIZE + 3)


def test_policy_files_survive_changes_to_sections_they_do_not_depend_on(tmp_path):
    """A format-1 header holds the whole config: a key renamed since, outside the search
    sections, does not make it unloadable; an unknown format is refused by name."""
    net = QNetwork(75, tuple(CFG.train.hidden))
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE)))
    config = to_dict(CFG)
    config["hardware"]["a_key_renamed_since"] = config["hardware"].pop("camera_width")
    header = {"kind": "dqn-policy", "obs_size": OBS_SIZE, "num_actions": 75,
              "hidden": list(CFG.train.hidden), "config": config, "iteration": 3}
    old = save(tmp_path / "v1.msgpack", {"params": params}, header)
    cfg, _, loaded, _ = load_policy(old)
    assert cfg.env == CFG.env and cfg.fusion == CFG.fusion and cfg.hardware == DEFAULTS.hardware
    np.testing.assert_array_equal(jax.tree.leaves(loaded)[0], jax.tree.leaves(params)[0])
    config["env"]["a_key_renamed_since"] = 1  # a search section must still match exactly
    bad = save(tmp_path / "bad.msgpack", {"params": params}, {**header, "config": config})
    with pytest.raises(CheckpointError, match="a_key_renamed_since"):
        load_policy(bad)
    new = save(tmp_path / "v9.msgpack", {"params": params}, {**header, "policy_format": 9})
    with pytest.raises(CheckpointError, match="'policy_format' is 9"):
        load_policy(new)


def test_shipped_policy_loads():
    cfg, net, params, header = load_policy(ROOT / "checkpoints/policy.msgpack")
    assert header["obs_size"] == OBS_SIZE and net.num_actions == 75


RESUME_SETTINGS = ["train.checkpoint_interval=10", "train.eval_episodes=2"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The run directory of one uninterrupted smoke run on one device."""
    from agents.search import trainer

    out = tmp_path_factory.mktemp("full")
    trainer.run_training(load_config(ROOT / "configs/smoke.yaml", RESUME_SETTINGS), out)
    return out


def _params(run_dir):
    return jax.tree.leaves(load_policy(run_dir / "policy.msgpack")[2])


def _metrics(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_resume_gives_the_same_result_as_an_uninterrupted_run(tmp_path, uninterrupted,
                                                              monkeypatch):
    """Killed at the worst instant (the last chunk's metrics row written, its policy and
    checkpoint not), --resume redoes that chunk from the checkpoint before and ends as the
    uninterrupted run: the same parameters, one metrics row per chunk."""
    from agents.search import trainer

    cfg = load_config(ROOT / "configs/smoke.yaml", RESUME_SETTINGS)

    class Killed(BaseException):  # nothing in the trainer catches it, as with SIGKILL
        pass

    real = trainer.save_policy

    def dies_at_the_last(path, network, params, cfg_, iteration, **kw):
        if iteration == cfg.train.iterations:
            raise Killed
        return real(path, network, params, cfg_, iteration, **kw)

    monkeypatch.setattr(trainer, "save_policy", dies_at_the_last)
    with pytest.raises(Killed):
        trainer.run_training(cfg, tmp_path / "cut")
    monkeypatch.undo()
    header, _ = read_header(tmp_path / "cut" / trainer.CHECKPOINT)
    assert header["iteration"] == 10
    assert [r["iteration"] for r in _metrics(tmp_path / "cut")] == [10.0, 20.0]
    with pytest.raises(FileExistsError):
        trainer.run_training(cfg, tmp_path / "cut")
    trainer.run_training(cfg, tmp_path / "cut", resume=True)
    for a, b in zip(_params(uninterrupted), _params(tmp_path / "cut")):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    def timeless(rows):
        return [{k: v for k, v in r.items() if k != "env_steps_per_second"} for r in rows]
    assert timeless(_metrics(tmp_path / "cut")) == timeless(_metrics(uninterrupted))
    other = load_config(ROOT / "configs/smoke.yaml", [*RESUME_SETTINGS, "train.seed=5"])
    with pytest.raises(CheckpointError, match="config_hash"):
        trainer.run_training(other, tmp_path / "cut", resume=True)


# Process PID of NUM over localhost (gloo collectives), each with DEVICES forced host devices:
# the smoke run of `uninterrupted`, cut after its first chunk and resumed, then the devices that
# hold the initial environment state.
MULTI_HOST_RUN = """
import os, sys
root, out, devices, pid, num, port = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:7])
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")  # the suite's (tests/conftest.py)
                           + f" --xla_force_host_platform_device_count={devices}")
sys.path.insert(0, root)
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(f"localhost:{port}", num_processes=num, process_id=pid)
jax.config.update("jax_compilation_cache_dir", os.path.join(out, "cache"))  # process 0 writes
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # it: the resumes hit
from agents.search import trainer
from envs.scenes import load_bank
from rfusion_jax.config import load_config, to_dict
from rfusion_jax.files import repo_path
cfg = load_config(os.path.join(root, "configs/smoke.yaml"), SETTINGS)

class Stop(Exception):
    pass

def stop(record):
    raise Stop

try:
    trainer.run_training(cfg, out, on_chunk=stop)
except Stop:
    pass
from jax.experimental import multihost_utils
multihost_utils.sync_global_devices("cut")  # process 0 has written the checkpoint
trainer.run_training(cfg, out, resume=True)
bank = load_bank(repo_path(cfg.train.bank))
carry = trainer.programs_for(cfg, bank).init(jax.random.PRNGKey(0))  # the run's own init
print("env state on", len(carry.env_state.possible.sharding.device_set), "of",
      jax.device_count(), "devices in", jax.process_count(), "processes")
""".replace("SETTINGS", repr(RESUME_SETTINGS))


def test_multi_host_sharded_run_agrees_with_one_device(tmp_path, uninterrupted):
    """Environments split over 2 processes of 2 devices each (the multi-host path:
    `jax.distributed.initialize`, checkpoints gathered from both, a resume placed back onto
    both) give the run of one device: the same episodes and evaluations, and parameters within
    Adam's step size (XLA sums the minibatch gradient in another order)."""
    import socket
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(MULTI_HOST_RUN)
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    runs = [subprocess.Popen([sys.executable, str(script), str(ROOT), str(tmp_path / "hosts"),
                              "2", str(i), "2", str(port)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=900) for p in runs]
    for p, (stdout, stderr) in zip(runs, outs):
        assert p.returncode == 0, stderr[-3000:]
        assert "env state on 4 of 4 devices in 2 processes" in stdout
    got, want = _metrics(tmp_path / "hosts"), _metrics(uninterrupted)
    assert [r["iteration"] for r in got] == [10.0, 20.0]
    for r, w in zip(got, want):
        for k in ("episodes", "mean_return", "mean_travel", "eval_median_error_m",
                  "eval_median_travel_m"):
            assert r[k] == pytest.approx(w[k], rel=1e-5), k
    lr = load_config(ROOT / "configs/smoke.yaml").train.learning_rate
    for a, b in zip(_params(uninterrupted), _params(tmp_path / "hosts")):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=5 * lr)
