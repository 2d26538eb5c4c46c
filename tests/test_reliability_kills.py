"""Kill-safe writes (issue 20, item 2): each writer the commands use (`rfusion train`'s
checkpoints, `rfusion scenes`' banks, `rfusion eval`'s outputs, `rfusion run`'s recordings) is
SIGKILLed at random moments while it writes version after version; the file left behind always
loads and holds one complete version (a recording: every complete event, in order). A full disk
(ENOSPC) gives one clear error naming the file and leaves the previous one in place. A real
`rfusion train`, killed at a random moment, resumes with `--resume` to exactly the result of an
uninterrupted run."""

import errno
import json
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from reliability import (
    OUTCOMES,
    bank_version,
    checkpoint_version,
    dump_outcomes,
    eval_version,
    recording_event,
    write_banks,
    write_checkpoints,
    write_eval_outputs,
    write_recording,
)

import rfusion_cli
from agents.checkpoint import read_header, save
from envs import scenes
from envs.scenes import load_bank, save_bank
from hardware.recording import Recorder, read_session
from rfusion_jax.files import write_atomic, write_npz_atomic

ROOT = Path(__file__).resolve().parents[1]
BANK = ROOT / "data" / "eval_los_scattered.npz"
KILLS = 25  # per writer
PRELOAD = ["reliability"]  # the writers and everything they import


def _kill_at_random(target, args, rng, window: float) -> None:
    """Starts `target(*args, ready)` in a fresh process (forked from a server that has the
    modules imported), waits for its first complete write, then SIGKILLs it after a uniform
    random delay in [0, window) s."""
    ctx = multiprocessing.get_context("forkserver")
    ready = ctx.Event()
    proc = ctx.Process(target=target, args=(*args, ready), daemon=True)
    proc.start()
    assert ready.wait(60), "the writer never completed a first write"
    time.sleep(rng.uniform(0, window))
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
    assert proc.exitcode == -signal.SIGKILL


@pytest.fixture(scope="module", autouse=True)
def forkserver():
    """A fork server with the writers imported, so a writer starts in milliseconds. (Python
    3.11's fork server imports its preload before it applies the parent's sys.path: pass the
    path in PYTHONPATH while it starts.)"""
    from multiprocessing import forkserver
    multiprocessing.set_forkserver_preload(PRELOAD)
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), str(ROOT), old or ""])
    try:
        forkserver.ensure_running()
    finally:
        if old is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = old
    yield
    dump_outcomes(os.environ.get("RFUSION_RELIABILITY_COUNTS"))


def _stale_temporaries(d: Path) -> int:
    """Temporary files a kill left (it landed inside a write): at most the last kill's, since
    the next writer's first write removes those of dead writers (`remove_stale_temporaries`)."""
    stale = len(list(d.glob(".*.tmp")))
    assert stale <= 1, f"{stale} temporary files: those of killed writers accumulate"
    return stale


def test_killed_checkpoint_writer_leaves_a_complete_loadable_checkpoint(tmp_path):
    rng, path, torn, seen = random.Random(1), tmp_path / "checkpoint.msgpack", 0, set()
    for _ in range(KILLS):
        _kill_at_random(write_checkpoints, (path,), rng, 0.15)
        header, state = read_header(path)  # verifies the checksum
        i = header["iteration"]
        assert all(np.array_equal(state[f"['{k}']"], v) for k, v in
                   checkpoint_version(i).items())
        torn += _stale_temporaries(tmp_path)
        seen.add(i)
    OUTCOMES["checkpoint", "SIGKILL", "inside a write"] += torn
    assert torn > 0 and len(seen) > 1, "no kill landed inside a write: the test tests nothing"


def test_killed_bank_writer_leaves_a_complete_loadable_bank(tmp_path):
    rng, path, torn = random.Random(2), tmp_path / "bank.npz", 0
    original = load_bank(BANK)
    for _ in range(KILLS):
        _kill_at_random(write_banks, (path,), rng, 0.3)
        got = load_bank(path)
        want = bank_version(original, int(got.attempts[0]))
        for k in scenes.BANK_ARRAYS:
            np.testing.assert_array_equal(getattr(got, k), getattr(want, k), err_msg=k)
        torn += _stale_temporaries(tmp_path)
    OUTCOMES["bank", "SIGKILL", "inside a write"] += torn
    assert torn > 0, "no kill landed inside a write: the test tests nothing"


def test_killed_eval_writer_leaves_complete_loadable_outputs(tmp_path):
    rng, torn = random.Random(3), 0
    for _ in range(KILLS):
        _kill_at_random(write_eval_outputs, (tmp_path,), rng, 0.1)
        summary = json.loads((tmp_path / "summary.json").read_text())
        i = summary["iteration"]
        assert summary == eval_version(i)[0]
        with np.load(tmp_path / "episodes.npz", allow_pickle=False) as z:
            j = int(z["rfusion.error"][0])
            np.testing.assert_array_equal(z["rfusion.error"], eval_version(j)[1]["rfusion.error"])
        assert j in (i - 1, i), "episodes.npz is from neither this summary nor the one before"
        torn += _stale_temporaries(tmp_path)
    OUTCOMES["eval outputs", "SIGKILL", "inside a write"] += torn
    assert torn > 0, "no kill landed inside a write: the test tests nothing"


def test_killed_recorder_leaves_every_complete_event_readable(tmp_path):
    rng, cut, lengths = random.Random(4), 0, set()
    for k in range(KILLS):
        path = tmp_path / f"session-{k}.jsonl"
        _kill_at_random(write_recording, (path,), rng, 0.1)
        header, events = read_session(path)  # drops a torn last line
        assert header["seed"] == 0 and len(events) >= 1
        for i, e in enumerate(events):
            assert e["index"] == i and e["depth"]["shape"] == [256, 256]
        cut += not path.read_bytes().endswith(b"\n")  # rare: a line is one write() call
        lengths.add(len(events))
    OUTCOMES["recording", "SIGKILL", "inside a line"] += cut
    assert len(lengths) > 1, "every kill came at the same event: the test tests nothing"


def test_a_write_removes_the_temporaries_of_dead_writers_only(tmp_path):
    import socket
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    host = socket.gethostname()
    stale = tmp_path / f".summary.json.{host}.{dead}.abc.tmp"
    live = tmp_path / f".summary.json.{host}.{os.getpid()}.def.tmp"
    other = tmp_path / f".summary.json.another-host.{dead}.ghi.tmp"
    for p in (stale, live, other):
        p.write_bytes(b"half a file")
    write_atomic(tmp_path / "summary.json", b"{}")
    assert not stale.exists() and live.exists() and other.exists()


# --- a recording cut mid-line, replayed ---------------------------------------------------------

def test_recording_cut_mid_line_replays_up_to_its_last_complete_call(tmp_path):
    """`rfusion replay`'s Replay answers every complete recorded call and then says where the
    recording ends."""
    from hardware.backends import Replay, ReplayMismatch
    path = tmp_path / "s.jsonl"
    rec = Recorder(path, {"seed": 0})
    for i in range(5):
        rec.write("call", device="arm", method="pose", args=[i], result=float(i), now=0.1 * i)
    rec.close()
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) - 17])  # the fifth call torn mid-line
    _, events = read_session(path)
    replay = Replay(events)
    assert [replay.call("arm", "pose", i)[0] for i in range(4)] == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ReplayMismatch, match="the recording ends after 4 calls"):
        replay.call("arm", "pose", 4)


# --- a full disk --------------------------------------------------------------------------------

@pytest.fixture
def full_disk(monkeypatch):
    """Every write through `rfusion_jax.files` fails as on a full disk, half-way through."""
    import rfusion_jax.files as files
    real = files.os.fdopen

    class Full:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            self.f.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fdopen", lambda fd, mode: Full(real(fd, mode)))


@pytest.mark.parametrize("writer", ["checkpoint", "bank", "summary", "episodes"])
def test_full_disk_names_the_file_and_leaves_the_previous_one(tmp_path, writer, request):
    name, write = {
        "checkpoint": ("c.msgpack", lambda p, i: save(p, checkpoint_version(i), {"i": i})),
        "bank": ("b.npz", lambda p, i: save_bank(bank_version(load_bank(BANK), i), p)),
        "summary": ("summary.json", lambda p, i: write_atomic(p, json.dumps(
            eval_version(i)[0]).encode())),
        "episodes": ("episodes.npz", lambda p, i: write_npz_atomic(p, eval_version(i)[1])),
    }[writer]
    path = tmp_path / name
    write(path, 1)
    before = path.read_bytes()
    request.getfixturevalue("full_disk")
    with pytest.raises(OSError) as e:
        write(path, 2)
    assert e.value.errno == errno.ENOSPC
    assert str(path) in str(e.value) and "previous file (if any) is unchanged" in str(e.value)
    assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))


def test_full_disk_in_rfusion_scenes_is_one_line_and_keeps_the_old_bank(tmp_path, capsys,
                                                                       monkeypatch, full_disk):
    path = tmp_path / "bank.npz"
    path.write_bytes(BANK.read_bytes())
    monkeypatch.setattr(scenes, "generate_bank", lambda *a, **k: load_bank(BANK))
    code = rfusion_cli.main(["scenes", "--category", "los_scattered", "--count", "1",
                             "--out", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(path) in err[0] and "No space left" in err[0]
    assert path.read_bytes() == BANK.read_bytes()


def test_recording_on_a_full_disk_keeps_every_complete_event(tmp_path):
    path = tmp_path / "s.jsonl"
    rec = Recorder(path, {"seed": 0})
    rec.write("call", **recording_event(0))
    real = rec._file.write

    def full(text):
        real(text[: len(text) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")
    rec._file.write = full
    with pytest.raises(OSError):
        rec.write("call", **recording_event(1))
    rec._file.flush()
    _, events = read_session(path)
    assert [e["index"] for e in events] == [0]


# --- a real `rfusion train`, killed, resumed ----------------------------------------------------

TRAIN = ["--config", str(ROOT / "configs" / "smoke.yaml"), "--set",
         "train.checkpoint_interval=10", "--set", "train.eval_episodes=2"]


def _train(args, env):
    return subprocess.Popen([sys.executable, str(ROOT / "rfusion_cli.py"), "train", *args],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # three smoke-sized `rfusion train` processes
def test_rfusion_train_killed_at_random_resumes_to_the_uninterrupted_result(tmp_path):
    """A real `rfusion train`, SIGKILLed at a random moment after its first checkpoint, resumes
    to the uninterrupted run's policy and checkpoint, bit for bit. The processes share the
    suite's compilation cache (tests/conftest.py), so they compile nothing test_dqn built."""
    from agents.search.dqn import load_policy
    env = dict(os.environ)
    full, cut = tmp_path / "full", tmp_path / "cut"
    whole = _train([*TRAIN, "--out", str(full)], env)
    killed = _train([*TRAIN, "--out", str(cut)], env)
    ckpt = cut / "checkpoint.msgpack"
    while not ckpt.exists() and killed.poll() is None:  # the first chunk's checkpoint
        time.sleep(0.05)
    time.sleep(random.Random(5).uniform(0, 2.0))  # then anywhere in the rest of the run
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    header, _ = read_header(ckpt)  # intact, at a chunk boundary
    assert header["iteration"] in (10, 20)
    assert whole.wait() == 0, whole.stderr.read()[-2000:]
    resumed = _train([*TRAIN, "--resume", str(cut)], env)
    assert resumed.wait() == 0, resumed.stderr.read()[-2000:]
    (_, _, a, ha), (_, _, b, hb) = load_policy(full / "policy.msgpack"), load_policy(
        cut / "policy.msgpack")
    import jax
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert ha["iteration"] == hb["iteration"] == 20
    ca, sa = read_header(full / "checkpoint.msgpack")
    cb, sb = read_header(ckpt)
    assert ca == cb and sa.keys() == sb.keys()
    assert all(np.array_equal(sa[k], sb[k]) for k in sa)
