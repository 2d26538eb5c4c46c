"""The robot loop's safety under faults (issue 20, items 4 and 5).

The safety envelope as a property: over random policies (random action sequences, and the
policy's Q-network with random weights on the real observations), random scenes and start
poses, random frames, speed and acceleration caps, random grasps and random sensor faults
(hypothesis), no move that leaves the reach box (down to `hardware.min_fingertip_z` for the
fingertips), exceeds the speed or acceleration caps or tilts the gripper reaches the arm. What
is checked is what the UR5e driver sent to ur_rtde's `moveL` (tests/fake_ur_rtde.py records
it), converted back to the world frame here with scipy, not the runner's own checks.

Fault injection: a short simulated session (search, then one grasp that lifts nothing) is run
once clean; then each fault is injected at every step of it where the fault can happen, in
turn: a dropped connection, a timeout, a protective stop, a stale, NaN or negative reading and a
Ctrl-C at each device call, an exception inside a jitted computation and a Ctrl-C at each
pipeline step, and a refused connection at each device's connect. After each, the arm was
stopped first (then the gripper, then the error was recorded), one line names the device at
fault and its address, the recording reads back, and `replay_session` (`rfusion replay`)
reproduces the session up to the fault. The counts go to OUTCOMES (tests/reliability.py) and
`RFUSION_RELIABILITY_COUNTS`.
"""

from __future__ import annotations

import copy
import dataclasses
import errno
import functools
import itertools
import math
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import fake_ur_rtde
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability import OUTCOMES, dump_outcomes
from scipy.spatial.transform import Rotation
from test_hardware_runner import POLICY, TINY, _header

from hardware.backends import Live
from hardware.interfaces import ProtectiveStop, SafetyState
from hardware.pipeline import load_pipeline
from hardware.recording import MemoryRecorder, Recorder, read_session
from hardware.runner import RunAborted, Runner
from hardware.safety import MAX_TILT
from hardware.session import make_devices, replay_session, robot_config, run_robot
from hardware.sim import SimArm, SimCamera, SimGripper, SimRanger
from rfusion_cli import error_line
from rfusion_jax.config import load_config
from rfusion_jax.types import GraspPose

ROOT = Path(__file__).resolve().parents[1]
SEED = 1
# a short session: at most four vantage points, then one grasp that lifts nothing ends it
SHORT = [*TINY, "env.max_vantage_points=4", "retrieval.max_empty_grasps=1"]
# each stand-in answers at an address of its own, so that a line naming the wrong one fails
ADDRESSES = {"arm": "192.0.2.10:30004", "gripper": "192.0.2.10:63352",
             "camera": "USB serial 821312060042", "ranger": "192.0.2.20:5084"}
TIMEOUT_S = 0.1  # hardware.call_timeout_s of the timeout runs


@pytest.fixture(scope="module", autouse=True)
def _counts():
    yield
    dump_outcomes(os.environ.get("RFUSION_RELIABILITY_COUNTS"))


@pytest.fixture(scope="module")
def policy():
    """(cfg, network, params, header) of the shipped policy (agents.search.dqn.load_policy)."""
    from agents.search.dqn import load_policy
    return load_policy(POLICY)


@pytest.fixture(scope="module")
def cfg(policy):
    return robot_config(policy[0], load_config(ROOT / "configs" / "default.yaml"), SHORT)


@pytest.fixture(scope="module")
def pipeline(cfg):
    p = load_pipeline(cfg, POLICY)
    p.warm_up()
    return p


@pytest.fixture(scope="module")
def world(cfg):
    """The sim world at its start; each session runs on a copy (its updates replace arrays,
    never write into them)."""
    return make_devices(cfg, "sim", seed=SEED)["arm"].world


@pytest.fixture(scope="module")
def files():
    """A folder for the session files, in memory where the host has one (each event is
    fsynced: on a disk that is most of a short session's time)."""
    shm = Path("/dev/shm")
    with tempfile.TemporaryDirectory(dir=shm if shm.is_dir() else None) as d:
        yield Path(d)


def empty_grasp(cfg) -> Callable[..., GraspPose]:
    """A planner that grasps in a corner of the reach box where nothing lies."""
    hi = cfg.workspace.reach_upper
    g = GraspPose(centre=jnp.array([hi[0] - 0.05, hi[1] - 0.05, 0.02]), yaw=jnp.float32(0.0),
                  width=jnp.float32(0.05), quality=jnp.float32(0.9), valid=jnp.asarray(True))
    return lambda depth, cam_pos, cam_rot, estimate, avoid: g


# --- the faults ---------------------------------------------------------------------------------

STAMPED = {("arm", "tool_pose"), ("arm", "safety_state"), ("camera", "frame"), ("ranger", "read")}


def _reset(*a):
    raise ConnectionResetError(errno.ECONNRESET, "Connection reset by peer")


def _hang(run: Session, call, args):
    run.release.wait()  # the watchdog gives up first; the call never completes


def _ctrl_c(run: Session, call, args):
    """SIGINT to the main thread, which is waiting for this call (as a Ctrl-C would arrive)."""
    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
    run.release.wait()


def _protective(run: Session, call, args):
    dev = run.devices["arm"]
    if call.__name__ == "safety_state":
        return SafetyState("PROTECTIVE_STOP", False, time.monotonic())
    raise ProtectiveStop(dev.name, dev.address, "safety mode PROTECTIVE_STOP during the move")


def _stale(run: Session, call, args):
    r = call(*args)
    return dataclasses.replace(r, stamp=r.stamp - 10.0)


def _bad_value(value: float):
    """A reading with `value` where a number must be: the pose's x, a block of depth pixels,
    a valid reading's round trip."""
    def inject(run: Session, call, args):
        r = call(*args)
        if call.__name__ == "tool_pose":
            return dataclasses.replace(r, position=np.array([value, *r.position[1:]]))
        if call.__name__ == "frame":
            depth = r.depth.copy()
            depth[:4, :4] = value
            return dataclasses.replace(r, depth=depth)
        return dataclasses.replace(r, round_trip=value, valid=True)
    return inject


@dataclasses.dataclass(frozen=True)
class Fault:
    name: str
    where: Callable[[str, str], bool]   # (device, method) of the calls it can happen at
    inject: Callable[..., Any]          # (session, call, args): runs instead of the call
    timeout_s: float | None = None      # hardware.call_timeout_s for its runs


DEVICE_FAULTS = [
    Fault("dropped connection", lambda d, m: True, lambda run, call, args: _reset()),
    Fault("timeout", lambda d, m: True, _hang, TIMEOUT_S),
    Fault("protective stop", lambda d, m: (d, m) in {("arm", "safety_state"),
                                                      ("arm", "move_linear")}, _protective),
    Fault("stale reading", lambda d, m: (d, m) in STAMPED, _stale),
    Fault("NaN reading", lambda d, m: (d, m) in STAMPED - {("arm", "safety_state")},
          _bad_value(math.nan)),
    Fault("negative reading", lambda d, m: (d, m) in {("camera", "frame"), ("ranger", "read")},
          _bad_value(-0.4)),
    Fault("Ctrl-C", lambda d, m: True, _ctrl_c),
]


class JitFault(Exception):
    """Raised by the host callback inside the jitted tripwire."""


def _tripwire(armed):
    if armed:
        raise JitFault("injected inside the jitted pipeline")
    return np.zeros((), np.float32)


@jax.jit
def _jitted_tripwire(depth, armed):
    """`depth` unchanged, through a compiled program that fails (a runtime error raised inside
    XLA, as an out-of-memory would be) when `armed`."""
    return depth + jax.pure_callback(_tripwire, jax.ShapeDtypeStruct((), jnp.float32), armed)


class FaultyPipeline:
    """The pipeline, its `decide` counted: the `step`-th call passes its depth through a jitted
    tripwire that raises inside XLA ("exception"), or is interrupted by Ctrl-C, which Python
    delivers when the compiled call returns ("Ctrl-C")."""

    def __init__(self, pipeline, run: Session):
        self.pipe, self.run = pipeline, run
        self.env, self.blank, self.target = pipeline.env, pipeline.blank, pipeline.target

    def decide(self, s, key, wrist, yaw, depth, reading, fit_plane):
        run = self.run
        k = run.decides
        run.decides += 1
        run.timeline.append(("pipeline", "decide"))
        armed = run.fault == "exception" and k == run.step
        if k == run.step:
            run.fault_at = len(run.timeline) - 1
        out = self.pipe.decide(s, key, wrist, yaw, _jitted_tripwire(depth, armed), reading,
                               fit_plane=fit_plane)
        if run.fault == "Ctrl-C" and k == run.step:
            raise KeyboardInterrupt
        return out


class FaultyDevice:
    """A sim device answering at its own address; every call is put on the session's
    timeline, and the session's faulty step runs its fault instead of the call."""

    def __init__(self, key: str, device, run: Session):
        self.key, self.device, self.run = key, device, run
        self.name, self.address = device.name, ADDRESSES[key]
        self.dwell_s = getattr(device, "dwell_s", 0.0)

    def __getattr__(self, method: str):
        call, run = getattr(self.device, method), self.run

        def guarded(*args):
            k = len(run.device_steps)
            run.device_steps.append((self.key, method))
            run.timeline.append((self.key, method))
            if run.fault_device is not None and k == run.step:
                run.fault_at = len(run.timeline) - 1
                return run.fault_device.inject(run, call, args)
            return call(*args)
        return guarded


class TimelineRecorder(Recorder):
    """A session file that puts its `error` event on the timeline too."""

    def __init__(self, path, header, timeline):
        self.timeline = timeline
        super().__init__(path, header)

    def write(self, kind: str, **fields: Any) -> None:
        if kind == "error":
            self.timeline.append(("recorder", "error"))
        super().write(kind, **fields)


@dataclasses.dataclass
class Session:
    """One simulated session with at most one fault, at device call or pipeline call `step`."""

    fault: str | None = None
    fault_device: Fault | None = None
    step: int = -1
    fault_at: int | None = None  # where on the timeline the fault came
    timeline: list = dataclasses.field(default_factory=list)
    device_steps: list = dataclasses.field(default_factory=list)
    decides: int = 0
    release: threading.Event = dataclasses.field(default_factory=threading.Event)
    devices: dict = dataclasses.field(default_factory=dict)


def run_session(cfg, pipeline, world, path: Path, run: Session):
    """Runs the short session on a copy of `world` with `run`'s fault; returns (error or None,
    the sim arm)."""
    if run.fault_device is not None and run.fault_device.timeout_s is not None:
        cfg = robot_config(cfg, cfg, [f"hardware.call_timeout_s={run.fault_device.timeout_s}",
                                      "hardware.move_timeout_s=0.01"])
    world = copy.copy(world)
    sim = {"arm": SimArm(world), "gripper": SimGripper(world), "camera": SimCamera(world),
           "ranger": SimRanger(world)}
    run.devices = {k: FaultyDevice(k, d, run) for k, d in sim.items()}
    rec = TimelineRecorder(path, _header(cfg, SEED), run.timeline)
    runner = Runner(cfg, Live(cfg, run.devices, rec), FaultyPipeline(pipeline, run), rec, SEED,
                    planner=empty_grasp(cfg), log=lambda m: None)
    try:
        runner.run(str(path))
        return None, sim["arm"]
    except RunAborted as e:
        return e, sim["arm"]
    finally:
        rec.close()
        run.release.set()


@pytest.fixture(scope="module")
def clean(cfg, pipeline, world, files):
    """The session without faults: its device calls and pipeline calls, in order."""
    run = Session()
    error, _ = run_session(cfg, pipeline, world, files / "clean.jsonl", run)
    assert error is None
    return run


def test_the_clean_session_makes_every_kind_of_device_call(clean):
    assert set(clean.device_steps) == {
        ("arm", "safety_state"), ("arm", "tool_pose"), ("arm", "move_linear"),
        ("gripper", "activate"), ("gripper", "open"), ("gripper", "close"),
        ("gripper", "object_detected"), ("camera", "frame"), ("ranger", "read")}
    assert clean.decides >= 2


def _check_stopped_named_recorded_replayed(cfg, path: Path, run: Session, error, arm, at: tuple,
                                           named: str):
    """The checks after one fault at `at` (device, method) of the timeline: the arm was
    stopped, then the gripper, then the error recorded; `named` is in the one line; the
    recording reads back; the replay reproduces it up to the fault."""
    k = run.fault_at
    assert k is not None and run.timeline[k] == at, f"the session never reached {at}"
    assert error is not None, f"the session went on past the fault at {at}"
    assert run.timeline[k + 1:] == [("arm", "stop"), ("gripper", "stop"), ("recorder", "error")]
    assert arm.stops == 1
    line = error_line("run", error)
    assert "\n" not in line and line.endswith("; the arm was stopped")
    assert named in line, line
    _, events = read_session(path)
    assert events[-1]["kind"] == "error" and events[-1]["stop"] == "the arm was stopped"
    r = replay_session(path, planner=empty_grasp(cfg), log=lambda m: None)
    assert r["identical"], f"replay differs at decision {r['first_difference']}"
    assert r["stopped"] == events[-1]["message"]


@pytest.mark.parametrize("fault", DEVICE_FAULTS, ids=lambda f: f.name)
def test_each_fault_at_every_device_call_stops_the_arm_first_and_replays(
        cfg, pipeline, world, clean, files, fault):
    steps = [k for k, (d, m) in enumerate(clean.device_steps) if fault.where(d, m)]
    assert steps
    for k in steps:
        device, method = clean.device_steps[k]
        run = Session(fault=fault.name, fault_device=fault, step=k)
        path = files / f"{fault.name}-{k}.jsonl"
        error, arm = run_session(cfg, pipeline, world, path, run)
        _check_stopped_named_recorded_replayed(cfg, path, run, error, arm, (device, method),
                                               f"{run.devices[device].name} at "
                                               f"{ADDRESSES[device]}")
        OUTCOMES["robot session", fault.name, f"{device}.{method}: arm stopped, replayed"] += 1


@pytest.mark.parametrize("fault", ["exception", "Ctrl-C"])
def test_each_fault_at_every_pipeline_step_stops_the_arm_first_and_replays(
        cfg, pipeline, world, clean, files, fault):
    for k in range(clean.decides):
        run = Session(fault=fault, step=k)
        path = files / f"pipeline-{fault}-{k}.jsonl"
        error, arm = run_session(cfg, pipeline, world, path, run)
        named = "JitFault: injected inside the jitted pipeline" if fault == "exception" else \
            "interrupted (Ctrl-C)"
        _check_stopped_named_recorded_replayed(cfg, path, run, error, arm,
                                               ("pipeline", "decide"), named)
        OUTCOMES["robot session", f"pipeline {fault}", "decide: arm stopped, replayed"] += 1


# --- a refused connection at each device's connect ----------------------------------------------

DEVICE_NAMES = {"arm": "UR5e arm", "gripper": "Robotiq 2F-85", "camera": "RealSense D415",
                "ranger": "LLRP reader"}


@pytest.mark.parametrize("refused", ["arm", "gripper", "camera", "ranger"])
def test_a_refused_connection_at_each_connect_names_the_device_and_replays(
        cfg, files, monkeypatch, refused):
    """`rfusion run --robot ur5e` against the drivers' fakes (tests/test_hardware_drivers.py):
    the devices before `refused` connect, `refused` does not; the run stops in one line naming
    it, the devices that connected are closed, and the recording replays (to its end)."""
    from test_hardware_drivers import (
        BASE_START,
        TARGET_EPC,
        FakeController,
        FakeReader,
        FakeRobotiq,
        _closed_port,
        _fake_pyrealsense2,
        _fake_rtde,
    )
    order = ["arm", "gripper", "camera", "ranger"]
    up = order[:order.index(refused)]
    arm, gripper = FakeController(BASE_START), FakeRobotiq()
    _fake_rtde(monkeypatch, arm.server.port)
    _fake_pyrealsense2(monkeypatch)
    if refused == "camera":  # librealsense with no camera on the bus
        import pyrealsense2

        def no_device(self, config):
            raise RuntimeError("No device connected")
        monkeypatch.setattr(pyrealsense2.pipeline, "start", no_device)
    FakeReader(1.0).install(monkeypatch, TARGET_EPC)
    with socket.socket() as reader:
        reader.bind(("127.0.0.1", 0))
        reader.listen(8)
        ports = {"arm": arm.server.port, "gripper": gripper.server.port,
                 "ranger": reader.getsockname()[1], "camera": None}
        ports[refused] = _closed_port() if refused != "camera" else None
        hw = [f"hardware.rtde_port={ports['arm']}", f"hardware.gripper_port={ports['gripper']}",
              f"hardware.reader_port={ports['ranger']}", "hardware.host=127.0.0.1",
              "hardware.reader_host=127.0.0.1", f"hardware.epc={TARGET_EPC.upper()}",
              "hardware.connect_timeout_s=1.0", "hardware.llrp_dwell_s=0.05"]
        out = files / f"refused-{refused}"
        with pytest.raises(Exception) as e:
            run_robot("ur5e", ROOT / "configs" / "default.yaml", [*SHORT, *hw], POLICY, SEED,
                      out, log=lambda m: None)
    # the fake accepts on a thread of its own: let it take the connection the gripper's
    # driver opened (it only connects before the run stops) before the port closes
    deadline = time.monotonic() + 5.0
    while "gripper" in up and not gripper.server.conns and time.monotonic() < deadline:
        time.sleep(0.01)
    arm.server.close()
    gripper.server.close()
    line = error_line("run", e.value)
    address = f"127.0.0.1:{ports[refused]}" if refused != "camera" else "USB serial any"
    why = "no depth stream" if refused == "camera" else "unreachable"
    assert "\n" not in line and f"{DEVICE_NAMES[refused]} at {address}: {why}" in line, line
    assert ("stopScript" in arm.commands) == ("arm" in up)  # what connected was closed again
    assert bool(gripper.server.conns) == ("gripper" in up)
    path = next(out.glob("session-*.jsonl"))
    _, events = read_session(path)
    assert [e["kind"] for e in events] == ["error"] and events[0]["stop"] == "nothing was moving"
    r = replay_session(path, log=lambda m: None)
    assert r["identical"] and r["decisions"] == 0 and r["stopped"] == events[0]["message"]
    OUTCOMES["robot session", "refused connection", f"{refused} connect: named, replayed"] += 1


# --- the safety envelope as a property ------------------------------------------------------------

FLANGE_FROM_WRIST = np.diag([1.0, -1.0, -1.0])  # the TCP's z points down the gripper
CAMERA_FAULTS = ["NaN pixels", "negative pixels", "infinite pixels", "no depth", "far depth",
                 "stale"]
RANGER_FAULTS = ["no read", "NaN range", "negative range", "far range", "near range", "stale"]


def world_pose(cfg, base_pose) -> tuple[np.ndarray, np.ndarray]:
    """A moveL pose (base frame, TCP = flange, z down) as the wrist's world position and
    rotation, from `hardware.world_in_base` and `world_yaw_deg` (scipy, not the driver)."""
    hw = cfg.hardware
    yaw = Rotation.from_euler("z", hw.world_yaw_deg, degrees=True).as_matrix()
    base_pose = np.asarray(base_pose, np.float64)
    position = yaw.T @ (base_pose[:3] - np.asarray(hw.world_in_base))
    rotation = yaw.T @ Rotation.from_rotvec(base_pose[3:]).as_matrix() @ FLANGE_FROM_WRIST
    return position, rotation


def base_pose(cfg, position, yaw: float) -> list[float]:
    """The inverse of `world_pose` for a top-down wrist at `yaw`."""
    hw = cfg.hardware
    r = Rotation.from_euler("z", hw.world_yaw_deg, degrees=True)
    flange = r * Rotation.from_euler("z", yaw) * Rotation.from_matrix(FLANGE_FROM_WRIST)
    return [*(r.apply(position) + np.asarray(hw.world_in_base)), *flange.as_rotvec()]


def envelope_breaches(cfg, pose, speed, acceleration) -> list[str]:
    """What a moveL(pose, speed, acceleration) breaks of the safety envelope (README, Safety):
    the wrist inside the reach box, the fingertips at least `hardware.min_fingertip_z` above
    the table, speed and acceleration within their caps, the gripper looking straight down."""
    hw, ws = cfg.hardware, cfg.workspace
    if not (np.all(np.isfinite(pose)) and math.isfinite(speed) and math.isfinite(acceleration)):
        return [f"not finite: {pose}, {speed}, {acceleration}"]
    position, rotation = world_pose(cfg, pose)
    out = []
    for axis in (0, 1):
        if not ws.reach_lower[axis] - 1e-6 <= position[axis] <= ws.reach_upper[axis] + 1e-6:
            out.append(f"wrist {'xy'[axis]} = {position[axis]:.4f} m outside the reach box")
    if position[2] > ws.reach_upper[2] + 1e-6:
        out.append(f"wrist z = {position[2]:.4f} m above the reach box")
    fingertip = position + rotation @ np.asarray(cfg.retrieval.fingertip_offset)
    if fingertip[2] < hw.min_fingertip_z - 1e-6:
        out.append(f"fingertips at z = {fingertip[2]:.4f} m, below hardware.min_fingertip_z")
    if not 0.0 < speed <= hw.max_speed:
        out.append(f"speed {speed} m/s beyond hardware.max_speed")
    if not 0.0 < acceleration <= hw.max_acceleration:
        out.append(f"acceleration {acceleration} m/s² beyond hardware.max_acceleration")
    tilt = math.acos(max(-1.0, min(1.0, rotation[2, 2])))
    if tilt > MAX_TILT:
        out.append(f"the gripper tilts {math.degrees(tilt):.3f}° from straight down")
    return out


class ScriptedGripper:
    """The Gripper Protocol, holding or not as `holds` says in turn (no physics: what the arm
    is sent does not depend on what the fingers hold, only on the loop's path)."""

    name, address = "scripted gripper", "test"

    def __init__(self, holds: list[bool]):
        self.holds, self.closes = holds, 0

    def activate(self) -> None: ...

    def open(self, width=None) -> None: ...

    def close(self) -> None:
        self.closes += 1

    def stop(self) -> None: ...

    def width(self) -> float:
        return 0.0

    def object_detected(self) -> bool:
        return self.holds[(self.closes - 1) % len(self.holds)]

    def shutdown(self) -> None: ...


class SensorFaults:
    """A sim camera or ranger whose `k`-th reading goes wrong as `faults[k]` says."""

    def __init__(self, device, faults: dict[int, str]):
        self.device, self.faults, self.n = device, faults, 0
        self.name, self.address = device.name, device.address
        self.dwell_s = getattr(device, "dwell_s", 0.0)

    def intrinsics(self):
        return self.device.intrinsics()

    def frame(self):
        return self._faulty(self.device.frame())

    def read(self, epc):
        return self._faulty(self.device.read(epc))

    def close(self) -> None: ...

    def _faulty(self, r):
        kind = self.faults.get(self.n)
        self.n += 1
        if kind is None:
            return r
        if kind == "stale":
            return dataclasses.replace(r, stamp=r.stamp - 5.0)
        if hasattr(r, "depth"):
            depth = r.depth.copy()
            value = {"NaN pixels": math.nan, "negative pixels": -0.3, "infinite pixels": math.inf,
                     "no depth": 0.0, "far depth": 5.0}[kind]
            depth[: depth.shape[0] // 2 if "pixels" in kind else None] = value
            return dataclasses.replace(r, depth=depth)
        if kind == "no read":
            return dataclasses.replace(r, valid=False)
        rt = {"NaN range": math.nan, "negative range": -0.5, "far range": 20.0,
              "near range": 0.01}[kind]
        return dataclasses.replace(r, round_trip=rt, valid=True)


@pytest.fixture(scope="module")
def q_networks(policy):
    """seed -> the greedy action of the shipped policy's Q-network (agents.search.dqn.QNetwork) with
    random weights drawn from `seed`: `greedy(seed)(obs)`, compiled once for all weights."""
    from agents.search.dqn import OBS_SIZE
    network = policy[1]
    act = jax.jit(lambda params, obs: jnp.argmax(network.apply(params, obs[None])[0]))
    init = jax.jit(lambda key: network.init(key, jnp.zeros((1, OBS_SIZE))))
    return lambda seed: functools.partial(act, init(jax.random.PRNGKey(seed)))


class RandomPolicy:
    """The pipeline with its policy replaced: the state, stopping rule and observation are the
    real ones; the action is the next of `actions`, or a random Q-network's (`q_networks`)."""

    def __init__(self, pipeline, policy, q_networks):
        self.pipe, self.env, self.blank = pipeline, pipeline.env, pipeline.blank
        self.target, self.t = pipeline.target, 0
        kind, arg = policy
        n = len(pipeline.env.actions)
        if kind == "actions":
            self.choose = lambda obs, t: arg[t % len(arg)] % n
        else:
            greedy = q_networks(arg)
            self.choose = lambda obs, t: int(greedy(obs))

    def decide(self, s, key, wrist, yaw, depth, reading, fit_plane):
        s, obs, _ = self.pipe.decide(s, key, wrist, yaw, depth, reading, fit_plane=fit_plane)
        self.t += 1
        return s, obs, jnp.int32(self.choose(np.asarray(obs), self.t - 1))


def planner_of(grasps: list[GraspPose]) -> Callable[..., GraspPose]:
    """A planner proposing `grasps` in turn, wherever they are."""
    turn = itertools.count()
    return lambda depth, cam_pos, cam_rot, estimate, avoid: grasps[next(turn) % len(grasps)]


_unit = st.floats(0.0, 1.0)
_grasp = st.builds(
    lambda cx, cy, cz, yaw, width, valid: (cx, cy, cz, yaw, width, valid),
    st.floats(-0.1, 1.1), st.floats(-0.1, 1.1), st.floats(-0.1, 0.3),
    st.floats(-math.pi, 2 * math.pi), st.floats(0.0, 0.12), st.booleans())
CASES = st.fixed_dictionaries({
    "scene": st.integers(0, 49), "seed": st.integers(0, 2**16),
    # the start pose, as fractions of the reach box: inside it, or (one time in four) anywhere
    # around it, where the runner must refuse to start
    "start": st.one_of(*[st.tuples(_unit, _unit, _unit)] * 3,
                       st.tuples(*[st.floats(-0.2, 1.2)] * 3)),
    "policy": st.one_of(
        st.tuples(st.just("actions"), st.lists(st.integers(0, 10**6), min_size=1, max_size=6)),
        st.tuples(st.just("network"), st.integers(0, 2**31 - 1))),
    "world_yaw_deg": st.floats(-180.0, 180.0), "world_in_base": st.tuples(
        st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-0.1, 0.3)),
    "max_speed": st.floats(0.02, 0.5), "speed": st.floats(0.05, 1.0),
    "max_acceleration": st.floats(0.1, 2.0), "acceleration": st.floats(0.05, 1.0),
    # the k-th frame or reading goes wrong; most sessions take fewer than 24 of either
    "camera_faults": st.dictionaries(st.integers(0, 24), st.sampled_from(CAMERA_FAULTS),
                                     max_size=2),
    "ranger_faults": st.dictionaries(st.integers(0, 24), st.sampled_from(RANGER_FAULTS),
                                     max_size=2),
    "protective_stop_at": st.none() | st.integers(0, 20),
    "grasps": st.lists(_grasp, min_size=1, max_size=3),
    "holds": st.lists(st.booleans(), min_size=1, max_size=3),
})


@pytest.fixture(scope="module")
def rtde_port():
    """A listening socket standing for the controller's RTDE port (the driver's probe): each
    connection is accepted and closed, so that the backlog never fills however many examples
    (and shrinks) hypothesis runs."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(8)

        def accept():
            while True:
                try:
                    conn, _ = s.accept()
                except OSError:  # closed at the end of the module
                    return
                conn.close()
        threading.Thread(target=accept, daemon=True).start()
        yield s.getsockname()[1]


def run_case(cfg, pipeline, q_networks, rtde_port, case):
    """One random session on the UR5e driver and the fake controller; returns the controller
    and the run's error (or None)."""
    from hardware.ur5e import UR5eArm
    hw = [f"hardware.{k}={case[k]}" for k in ("world_yaw_deg", "max_speed", "max_acceleration")]
    hw += [f"hardware.world_in_base=[{', '.join(map(str, case['world_in_base']))}]",
           f"hardware.speed={case['speed'] * case['max_speed']}",
           f"hardware.acceleration={case['acceleration'] * case['max_acceleration']}",
           "hardware.host=127.0.0.1", f"hardware.rtde_port={rtde_port}",
           f"hardware.sim_scene={case['scene']}", "retrieval.max_picks=3",
           "retrieval.max_localizations=2", "retrieval.max_empty_grasps=2",
           "hardware.max_staleness_s=2.0"]
    cfg = robot_config(cfg, cfg, hw)
    sim = make_devices(cfg, "sim", seed=case["seed"])
    world = sim["arm"].world
    lo, hi = np.asarray(cfg.workspace.reach_lower), np.asarray(cfg.workspace.reach_upper)
    world.position = lo + np.asarray(case["start"]) * (hi - lo)

    def moved(pose):
        position, rotation = world_pose(cfg, pose)
        world.move_to(position, math.atan2(rotation[1, 0], rotation[0, 0]))

    controller = fake_ur_rtde.Controller(base_pose(cfg, world.position, world.yaw), moved,
                                         case["protective_stop_at"])
    with pytest.MonkeyPatch.context() as mp:  # ur_rtde, as the driver imports it at connect
        for name, module in fake_ur_rtde.modules(controller).items():
            mp.setitem(sys.modules, name, module)
        arm = UR5eArm(cfg)
    lo_box = lo.copy()
    lo_box[2] = -0.1
    grasps = [GraspPose(centre=jnp.asarray(lo_box + np.array(g[:3]) * (hi - lo_box),
                                           jnp.float32),
                        yaw=jnp.float32(g[3]), width=jnp.float32(g[4]),
                        quality=jnp.float32(0.9), valid=jnp.asarray(g[5]))
              for g in case["grasps"]]
    devices = {"arm": arm, "gripper": ScriptedGripper(case["holds"]),
               "camera": SensorFaults(sim["camera"], case["camera_faults"]),
               "ranger": SensorFaults(sim["ranger"], case["ranger_faults"])}
    rec = MemoryRecorder()
    policy = RandomPolicy(pipeline, case["policy"], q_networks)
    runner = Runner(cfg, Live(cfg, devices, rec), policy, rec,
                    case["seed"], planner=planner_of(grasps), log=lambda m: None)
    error = None
    try:
        runner.run()
    except RunAborted as e:
        error = e
    finally:
        arm.close()
    return cfg, controller, error


@settings(max_examples=16, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=CASES)
def test_no_move_outside_the_safety_envelope_reaches_the_arm(cfg, pipeline, q_networks,
                                                            rtde_port, case):
    cfg, controller, error = run_case(cfg, pipeline, q_networks, rtde_port, case)
    moves = controller.moves_received()
    assert not controller.unexpected(), controller.unexpected()
    for k, (pose, speed, acceleration, _) in enumerate(moves):
        breaches = envelope_breaches(cfg, pose, speed, acceleration)
        assert not breaches, f"moveL {k + 1} of {len(moves)}: {breaches}"
    outcome = "ran to the end" if error is None else \
        f"stopped on {type(error.__cause__).__name__}"
    OUTCOMES["safety envelope", outcome, "sessions"] += 1
    OUTCOMES["safety envelope", outcome, "moveL commands checked"] += len(moves)
