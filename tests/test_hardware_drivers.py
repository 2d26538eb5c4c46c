"""The device drivers against fakes: a Robotiq URCap socket server and a UR controller on
loopback (behind fake ur-rtde modules), fake sllurp reports, a pyrealsense2 software-device
recording, synthetic BladeRF captures, and hand-eye poses; plus the phase-slope ranging."""

import json
import math
import socket
import sys
import threading
import time
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hardware.interfaces import (
    DeviceUnreachable,
    HardwareError,
    ProtectiveStop,
    StaleData,
)
from hardware.ranging import C, channel_round_trip
from rfusion_jax.config import WristConfig, config_from_dict


def _cfg(**hardware):
    return config_from_dict({"hardware": hardware})


def _top_down(yaw: float) -> np.ndarray:
    """The world-from-wrist rotation of a gripper looking straight down at `yaw` (scipy's)."""
    return Rotation.from_euler("z", yaw).as_matrix()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _LineServer:
    """A loopback TCP server answering each request line with the bytes `handle(line)`
    returns, exactly as returned (None: a stalled device that never answers)."""

    def __init__(self, handle):
        self.handle = handle
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.lock = threading.Lock()
        self.conns = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn):
        try:
            with conn, conn.makefile("rwb") as f:
                for raw in f:
                    with self.lock:
                        reply = self.handle(raw.decode().strip())
                    if reply is None:
                        continue
                    f.write(reply)
                    f.flush()
        except OSError:  # the test dropped the connection
            return

    def drop(self):
        """Closes every open connection (a link that goes down)."""
        for c in self.conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self):
        self.sock.close()


# --- Robotiq 2F-85 URCap socket --------------------------------------------------------------

class FakeRobotiq:
    """The URCap's ASCII socket as ur_rtde's clients and Robotiq's URScript expect it
    (ur_rtde `doc/_static/robotiq_gripper.py`: `_is_ack` is `data == b'ack'`, `_get_var`
    splits one `VAR value` reply; Robotiq's `rq_set_var` reads exactly 3 bytes): SET is
    answered by the bare bytes `ack`, GET by `VAR value` (with or without a newline, `get_newline`).

    The fingers move 255 counts per 0.05 s between mechanical end stops short of POS 0 and 255
    (`stops`, as a real 2F-85: ur_rtde's `auto_calibrate` measures them), stop at `object_at`
    when closing over an object (OBJ 2), and report OBJ 3 at the request or an end stop.
    GTO 0 stops them where they are. `stall` names a variable whose GET is never answered.
    """

    def __init__(self, object_at=None, fault=0, stops=(3, 228), get_newline=True, stall=None):
        self.v = {"ACT": 0, "GTO": 0, "POS": stops[0], "PRE": 0, "SPE": 0, "FOR": 0, "OBJ": 3,
                  "STA": 0, "FLT": fault}
        self.object_at, self.stops, self.t0, self.start, self.log = object_at, stops, 0.0, 0, []
        self.get_newline, self.stall = get_newline, stall
        self.server = _LineServer(self.handle)

    def _update(self):
        if self.v["STA"] == 1 and time.monotonic() - self.t0 > 0.02:
            self.v["STA"] = 3
        if self.v["OBJ"] == 0 and self.v["GTO"] == 1:
            goal = min(max(self.v["PRE"], self.stops[0]), self.stops[1])
            stop = goal
            if self.object_at is not None and goal > self.start and goal > self.object_at:
                stop = self.object_at
            step = int((time.monotonic() - self.t0) / 0.05 * 255)
            pos = self.start + np.sign(stop - self.start) * min(step, abs(stop - self.start))
            self.v["POS"] = int(pos)
            if pos == stop:
                self.v["OBJ"] = 2 if stop != goal else 3

    def handle(self, line):
        self.log.append(line)
        self._update()
        words = line.split()
        if words[0] == "GET" and len(words) == 2 and words[1] in self.v:
            if words[1] == self.stall:
                return None
            return f"{words[1]} {self.v[words[1]]}".encode() + (b"\n" if self.get_newline
                                                                 else b"")
        if words[0] == "SET" and len(words) % 2 == 1:
            pairs = dict(zip(words[1::2], map(int, words[2::2])))
            if pairs.get("ACT") == 0:
                self.v.update(ACT=0, STA=0)
            if pairs.get("ACT") == 1:
                self.v.update(ACT=1, STA=1)
                self.t0 = time.monotonic()
            if "POS" in pairs:
                self.v["PRE"] = pairs["POS"]
            for k in ("SPE", "FOR"):
                self.v[k] = pairs.get(k, self.v[k])
            if pairs.get("GTO") == 0:
                self.v.update(GTO=0, OBJ=3 if self.v["OBJ"] == 0 else self.v["OBJ"])
            if pairs.get("GTO") == 1:
                self.v.update(GTO=1, OBJ=0)
                self.start, self.t0 = self.v["POS"], time.monotonic()
            return b"ack"
        return b"?"


def _gripper(fake, **hw):
    from hardware.robotiq import RobotiqGripper
    return RobotiqGripper(_cfg(gripper_host="127.0.0.1", gripper_port=fake.server.port,
                               gripper_speed=200, gripper_force=30, **hw))


@pytest.mark.parametrize("get_newline", [True, False])
@pytest.mark.parametrize("object_at", [None, 120, 200])
def test_robotiq_speaks_the_bare_ack_protocol_and_closes_on_an_object(object_at, get_newline):
    fake = FakeRobotiq(object_at, get_newline=get_newline)
    g = _gripper(fake, gripper_open_pos=3, gripper_closed_pos=228, call_timeout_s=1.0)
    t0 = time.monotonic()
    g.activate()
    assert fake.v["STA"] == 3 and "SET ACT 1" in fake.log
    g.open(0.05)
    want = round(228 - 0.05 / 0.085 * (228 - 3))  # linear between the end stops
    assert fake.v["POS"] == want and g.width() == pytest.approx(0.05, abs=0.085 / 225)
    assert not g.object_detected()
    g.close()
    assert g.object_detected() == (object_at is not None and object_at > want)
    assert "SET POS 255 SPE 200 FOR 30 GTO 1" in fake.log
    assert time.monotonic() - t0 < 1.0  # no exchange waited out a timeout
    g.shutdown()
    fake.server.close()


def test_robotiq_calibration_measures_the_end_stops_and_refuses_a_held_object():
    fake = FakeRobotiq(stops=(4, 226))
    g = _gripper(fake, call_timeout_s=1.0)
    assert g.calibrate() == (4, 226)
    g.open(0.085)
    assert fake.v["POS"] == 4 and g.width() == pytest.approx(0.085)
    fake.object_at = 150
    with pytest.raises(HardwareError, match=r"Robotiq 2F-85 at .*calibration: the fingers "
                       r"stopped on something \(OBJ 2\) at POS 150"):
        g.calibrate()
    g.shutdown()
    fake.server.close()


def test_robotiq_fault_stall_and_refused_connection_name_the_gripper_and_stop_it():
    fake = FakeRobotiq(fault=7)
    g = _gripper(fake)
    with pytest.raises(HardwareError, match=r"Robotiq 2F-85 at 127\.0\.0\.1:\d+: fault FLT 7 .*"
                       r"the fingers were stopped \(GTO 0\)"):
        g.close()
    assert fake.log[-1] == "SET GTO 0"
    fake.server.close()
    # a gripper that stops answering: one deadline for the whole call, then a stop
    fake = FakeRobotiq(stall="OBJ")
    g = _gripper(fake, call_timeout_s=0.5)
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match=r"no complete answer to 'GET OBJ' in time.*"
                       r"the fingers were stopped"):
        g.close()
    assert time.monotonic() - t0 < 0.5 + 0.5 + 0.2  # the call's budget, then the stop's
    assert fake.log[-1] == "SET GTO 0"
    fake.server.close()
    port = _closed_port()
    t0 = time.monotonic()
    with pytest.raises(DeviceUnreachable, match=f"Robotiq 2F-85 at 127.0.0.1:{port}"):
        _gripper(types.SimpleNamespace(server=types.SimpleNamespace(port=port)))
    assert time.monotonic() - t0 < 3.0


def test_device_clock_keeps_the_least_delay_so_late_readings_show_their_age():
    from hardware.interfaces import DeviceClock
    clock = DeviceClock()
    for device, arrived in ((10.0, 110.3), (11.0, 111.1), (13.0, 115.0)):  # the last: late
        clock.observe(device, arrived)
    assert clock.offset == pytest.approx(100.1)
    assert 115.0 - clock.host(13.0) == pytest.approx(1.9)


# --- UR5e behind fake ur-rtde modules talking to a fake controller on loopback ----------------

class FakeController:
    """A UR e-Series controller on loopback, as ur_rtde exposes it.

    - RTDE `timestamp`: seconds since the controller started, on a 500 Hz frame clock
      (RTDE guide: output `timestamp`; ur_rtde `getTimestamp`).
    - `moveL(..., asynchronous=True)` returns at once; the control script starts the operation
      `START_DELAY` s later, and only then does the async status word change: ur_rtde's
      `AsyncOperationStatus` (rtde_control_interface.h) packs the operation id in bits 24-30
      (incremented whenever an async operation starts) and the running flag in bit 15.
    - Linear moves at the commanded speed; the rotation turns with the position.
    - `failure` once a move is `at` done: "protective_stop" (safety mode 3), "stall" (the
      timestamp stops advancing), "drop" (the link goes down for `DROP_S` and comes back, as
      ur_rtde's reconnect brings it back: `isConnected()` is False meanwhile), "no_start" (the
      command is accepted but never started); "refuse_watchdog": `setWatchdog` returns False.
    """

    START_DELAY, DROP_S = 0.02, 0.3

    def __init__(self, base_pose, failure=None, at=0.3):
        self.pose = np.array(base_pose, float)
        self.mode, self.failure, self.at = 1, failure, at
        self.move, self.pending, self.stalled_ts, self.down_until = None, None, None, 0.0
        self.op_id, self.commands = 0, []
        self.t0 = time.monotonic()
        self.server = _LineServer(self.handle)

    def _tick(self):
        now = time.monotonic()
        if self.pending is not None and now >= self.pending[-1] + self.START_DELAY \
                and self.failure != "no_start":
            self.move, self.pending = self.pending, None
            self.op_id = (self.op_id + 1) % 128
        if self.move is not None:
            start, goal, speed, t_start = self.move
            dist = max(np.linalg.norm(goal[:3] - start[:3]), 1e-3)  # a turn in place: 1 mm
            frac = min(1.0, speed * (now - t_start - self.START_DELAY) / dist)
            if self.failure in ("protective_stop", "stall", "drop") and frac >= self.at:
                frac = self.at
                if self.failure == "protective_stop":
                    self.mode, self.move = 3, None
                elif self.failure == "stall" and self.stalled_ts is None:
                    self.stalled_ts = self._ts(now)
                elif self.failure == "drop" and not self.down_until:
                    self.down_until = now + self.DROP_S
            rot = Rotation.from_rotvec([start[3:], goal[3:]])
            turn = (rot[1] * rot[0].inv()).as_rotvec() * frac
            self.pose = np.concatenate([start[:3] + frac * (goal[:3] - start[:3]),
                                        (Rotation.from_rotvec(turn) * rot[0]).as_rotvec()])
            if frac >= 1.0:
                self.pose[3:] = goal[3:]
                self.move = None
        return now

    def _ts(self, now):
        return round((now - self.t0) * 500) / 500

    def handle(self, line):
        return (self.answer(line) + "\n").encode()

    def status_word(self):
        return (self.op_id << 24) | (0x8000 if self.move is not None else 0)

    def answer(self, line):
        op, *args = json.loads(line)
        now = self._tick()
        self.commands.append(op)
        if op == "pose":
            return json.dumps(self.pose.tolist())
        if op == "mode":
            return json.dumps(self.mode)
        if op == "timestamp":
            return json.dumps(self.stalled_ts if self.stalled_ts is not None else self._ts(now))
        if op == "connected":
            return json.dumps(not self.down_until or now >= self.down_until)
        if op == "moveL":
            self.pending = (self.pose.copy(), np.array(args[0], float), args[1], now)
            return "true"
        if op == "stopL":
            self.move = self.pending = None
            return "true"
        if op == "status":
            return json.dumps(self.status_word())
        if op == "setWatchdog":
            return json.dumps(self.failure != "refuse_watchdog")
        return "true"  # setTcp, kickWatchdog, limits, stopScript, disconnect


def _fake_rtde(monkeypatch, port):
    """ur_rtde's Python modules as the driver uses them, talking to a FakeController."""
    class Client:
        def __init__(self, host, *a, **k):
            self.sock = socket.create_connection((host, port), timeout=2.0)
            self.f = self.sock.makefile("rwb")
            self.lock = threading.Lock()

        def rpc(self, *call):
            with self.lock:
                self.f.write((json.dumps(call) + "\n").encode())
                self.f.flush()
                return json.loads(self.f.readline())

        def isConnected(self):
            return self.rpc("connected")

    class Receive(Client):
        def getActualTCPPose(self):
            return self.rpc("pose")

        def getSafetyMode(self):
            return self.rpc("mode")

        def getTimestamp(self):
            return self.rpc("timestamp")

        def disconnect(self):
            self.sock.close()

    class AsyncOperationStatus:  # ur_rtde rtde_control_interface.h: the status word's bits
        def __init__(self, value):
            self.status = value

        def isAsyncOperationRunning(self):
            return bool(self.status & 0x8000)

        def operationId(self):
            return (self.status >> 24) & 0x7F

    class Control(Client):
        def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False):
            return self.rpc("moveL", list(pose), speed, acceleration)

        def stopL(self, a=10.0, asynchronous=False):
            return self.rpc("stopL", a)

        def getAsyncOperationProgressEx(self):
            return AsyncOperationStatus(self.rpc("status"))

        def __getattr__(self, name):  # setTcp, setWatchdog, kickWatchdog, ...
            return lambda *a: self.rpc(name, *a)

    monkeypatch.setitem(sys.modules, "rtde_receive",
                        types.SimpleNamespace(RTDEReceiveInterface=Receive))
    monkeypatch.setitem(sys.modules, "rtde_control",
                        types.SimpleNamespace(RTDEControlInterface=Control))


def _ur_cfg(port, **more):
    return _cfg(host="127.0.0.1", rtde_port=port, speed=0.25, max_speed=0.25,
                max_staleness_s=0.2, **more)


BASE_START = [0.5, 0.0, 0.4, math.pi, 0.0, 0.0]  # world (0, 0, 0.4), yaw 0, looking down


@pytest.fixture
def controller(monkeypatch):
    """make(failure, at, **hardware) -> (fake, arm); every arm and fake is closed afterwards."""
    fakes, arms = [], []

    def make(failure=None, at=0.3, **hw):
        from hardware.ur5e import UR5eArm
        fakes.append(FakeController(BASE_START, failure=failure, at=at))
        _fake_rtde(monkeypatch, fakes[-1].server.port)
        arms.append(UR5eArm(_ur_cfg(fakes[-1].server.port, **hw)))
        return fakes[-1], arms[-1]

    yield make
    for arm in arms:
        arm.close()
    for fake in fakes:
        fake.server.close()


def test_ur5e_moves_in_world_coordinates_and_reports_the_pose(controller):
    fake, arm = controller(world_yaw_deg=30.0)
    target, yaw = np.array([0.05, -0.03, 0.35]), 0.4
    arm.move_linear(target, _top_down(yaw), 0.25, 0.5)
    pose = arm.tool_pose()
    np.testing.assert_allclose(pose.position, target, atol=1e-3)
    np.testing.assert_allclose(pose.rotation, _top_down(yaw), atol=1e-9)
    # the base pose sent: world turned by 30° about z and shifted, flange z down
    sent = fake.pose
    r30 = Rotation.from_euler("z", 30, degrees=True)
    np.testing.assert_allclose(sent[:3], r30.apply(target) + [0.5, 0.0, 0.0], atol=1e-3)
    want = r30 * Rotation.from_euler("z", yaw) * Rotation.from_euler("x", 180, degrees=True)
    assert (Rotation.from_rotvec(sent[3:]) * want.inv()).magnitude() < 1e-9
    assert arm.safety_state().ok and "kickWatchdog" in fake.commands


def test_ur5e_turn_in_place_returns_only_after_the_controller_ran_it(controller):
    """In place the flange is at the target before the move starts: only the async operation
    status tells the move apart from done."""
    fake, arm = controller()
    arm.move_linear(np.array([0.0, 0.0, 0.4]), _top_down(0.5), 0.25, 0.5)
    assert fake.op_id == 1 and fake.move is None
    np.testing.assert_allclose(arm.tool_pose().rotation, _top_down(0.5), atol=1e-9)


def test_ur5e_a_stop_that_ends_a_turn_in_place_between_two_reads_is_not_an_arrival(monkeypatch):
    """The driver reads the safety mode, then the async status: a protective stop that lands
    between the two ends a turn in place where it began, within the arrive tolerance, so only
    a second look at the mode tells it from an arrival (a fresh clone's suite drew this race).
    The two are separate requests of two ur_rtde interfaces
    (`RTDEReceiveInterface::getSafetyMode`, rtde_receive_interface.h;
    `RTDEControlInterface::getAsyncOperationProgressEx`, rtde_control_interface.h), so the
    controller may change state between them."""
    from hardware.ur5e import UR5eArm

    class StopsAtTheStatusRead(FakeController):
        def answer(self, line):
            if json.loads(line)[0] == "status" and self.move is not None:
                self._tick()
                self.mode, self.move = 3, None  # after the driver's mode read of this poll
            return super().answer(line)

    fake = StopsAtTheStatusRead(BASE_START)
    _fake_rtde(monkeypatch, fake.server.port)
    arm = UR5eArm(_ur_cfg(fake.server.port))
    try:
        with pytest.raises(ProtectiveStop, match="safety mode PROTECTIVE_STOP during the move"):
            # slow (the fake turns in place as a 1 mm move): still running at the first read
            arm.move_linear(np.array([0.0, 0.0, 0.4]), _top_down(0.5), 0.002, 0.5)
        assert "stopL" in fake.commands
    finally:
        arm.close()
        fake.server.close()


@pytest.mark.parametrize("failure,error,message", [
    ("protective_stop", ProtectiveStop, "safety mode PROTECTIVE_STOP during the move"),
    ("stall", StaleData, "RTDE stream stalled"),
    ("drop", HardwareError, "the RTDE link dropped; ur_rtde's reconnect would leave"),
    ("no_start", HardwareError, r"the controller did not start the move .* within 1 s")])
def test_ur5e_stops_the_move_on_a_stop_a_stall_a_reconnect_or_no_start(controller, failure,
                                                                      error, message):
    fake, arm = controller(failure)
    with pytest.raises(error, match=f"UR5e arm at 127.0.0.1:{fake.server.port}: .*{message}"):
        arm.move_linear(np.array([0.1, 0.05, 0.35]), _top_down(0.0), 0.25, 0.5)
    assert "stopL" in fake.commands
    if failure == "drop":  # latched: the link came back, the session does not
        time.sleep(FakeController.DROP_S)
        kicks = fake.commands.count("kickWatchdog")
        with pytest.raises(HardwareError, match="RTDE link dropped"):
            arm.tool_pose()
        time.sleep(0.1)
        assert fake.commands.count("kickWatchdog") == kicks  # the controller will halt


def test_ur5e_stamps_readings_with_the_controllers_clock(controller):
    """A stream whose timestamps stop yields readings that age, whenever they are read."""
    fake, arm = controller()
    assert time.monotonic() - arm.tool_pose().stamp < 0.05
    fake.stalled_ts = fake._ts(time.monotonic())
    time.sleep(0.3)
    assert time.monotonic() - arm.tool_pose().stamp > 0.25
    assert time.monotonic() - arm.safety_state().stamp > 0.25


def test_ur5e_refused_watchdog_fails_at_connect(controller):
    with pytest.raises(HardwareError, match=r"UR5e arm at .*: setWatchdog\(10\.0\) was refused"):
        controller("refuse_watchdog")


def test_ur5e_stop_cancels_the_move_in_flight_and_close_sends_nothing_more(controller):
    fake, arm = controller()
    mover = threading.Thread(target=arm.move_linear, args=(
        np.array([0.1, 0.1, 0.35]), _top_down(0.0), 0.25, 0.5))
    mover.start()
    time.sleep(0.1)
    arm.stop()
    mover.join(0.1)
    assert not mover.is_alive()
    arm.close()
    time.sleep(0.1)
    assert fake.commands.count("stopL") == 1


def test_ur5e_unreachable_fails_within_the_connect_timeout():
    from hardware.ur5e import UR5eArm
    port = _closed_port()
    t0 = time.monotonic()
    with pytest.raises(DeviceUnreachable, match=f"UR5e arm at 127.0.0.1:{port}: unreachable"):
        UR5eArm(_cfg(host="127.0.0.1", rtde_port=port, connect_timeout_s=1.0))
    assert time.monotonic() - t0 < 2.0


@pytest.mark.parametrize("seed", range(6))
def test_rotvec_conversions_match_scipy(seed):
    from hardware.ur5e import matrix_to_rotvec, rotvec_to_matrix
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for angle in (rng.uniform(0, math.pi), math.pi, 1e-13):
        r = angle * axis
        np.testing.assert_allclose(rotvec_to_matrix(r), Rotation.from_rotvec(r).as_matrix(),
                                   atol=1e-12)
        back = Rotation.from_rotvec(matrix_to_rotvec(Rotation.from_rotvec(r).as_matrix()))
        assert (back * Rotation.from_rotvec(r).inv()).magnitude() < 1e-6


# --- Phase-slope ranging (LLRP, BladeRF) --------------------------------------------------------

def _phases(rng, freqs, round_trip, noise, pi_flips):
    """Wrapped phases 2π f d / c + φ₀ + noise (+ random π flips), and the unwrapped truth."""
    phi0 = rng.uniform(0, 2 * np.pi)
    n = noise * rng.normal(size=freqs.shape)
    clean = 2 * np.pi * freqs * round_trip / C + phi0 + n
    flips = np.pi * rng.integers(0, 2, freqs.shape) if pi_flips else 0.0
    return np.mod(clean + flips, 2 * np.pi), clean


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("pi_ambiguous", [True, False])
def test_channel_round_trip_matches_a_line_fit_of_the_unwrapped_phases(seed, pi_ambiguous):
    """One path: the estimator's delay is the maximum-likelihood one, which at small phase
    noise is the line fit of the unwrapped phases (float64 numpy reference)."""
    rng = np.random.default_rng(seed)
    if pi_ambiguous:  # an FCC reader: 50 channels of 500 kHz, each read a few times
        freqs = 902.75e6 + 0.5e6 * rng.integers(0, 50, 400)
    else:  # the BladeRF hops of §6.1
        freqs = np.arange(950e6, 1200e6 + 1, 27e6)
    d = rng.uniform(0.3, 2.5)
    wrapped, clean = _phases(rng, freqs, d, 0.01, pi_ambiguous)
    ok = np.ones(freqs.shape, bool)
    got, used = channel_round_trip(_cfg(), freqs, np.exp(-1j * wrapped), ok, pi_ambiguous)
    u = np.unique(freqs)
    m = 2.0 if pi_ambiguous else 1.0
    means = np.array([np.angle(np.mean(np.exp(1j * m * (clean[freqs == f] - clean[0]))))
                      for f in u])
    ref = np.polyfit(u, np.unwrap(means), 1)[0] * C / (2 * np.pi * m)
    assert used == len(u)
    assert got == pytest.approx(ref, abs=2e-3 if pi_ambiguous else 5e-4)
    noiseless, _ = channel_round_trip(_cfg(), freqs, np.exp(-1j * _phases(
        rng, freqs, d, 0.0, pi_ambiguous)[0]), ok, pi_ambiguous)
    assert noiseless == pytest.approx(d, abs=1e-4)


def test_channel_round_trip_removes_the_system_delay_and_needs_two_frequencies():
    rng = np.random.default_rng(0)
    freqs = np.arange(950e6, 1200e6 + 1, 27e6)
    wrapped, _ = _phases(rng, freqs, 0.8 + 4.0, 0.0, False)  # 4 m of cable: beyond one hop
    cfg, ok = _cfg(range_offset=4.0), np.ones(freqs.shape, bool)
    assert channel_round_trip(cfg, freqs, np.exp(-1j * wrapped), ok, False)[0] == \
        pytest.approx(0.8, abs=1e-4)
    assert math.isnan(channel_round_trip(cfg, freqs[:1], np.exp(-1j * wrapped[:1]), ok[:1],
                                         False)[0])


FCC_CHANNELS = 902.75e6 + 0.5e6 * np.arange(50)


class FakeReader:
    """An FCC Impinj reader as sllurp 3.0.5 (llrp.py, llrp_proto.py) presents it.

    - `llrp.capabilities`: the decoded GET_READER_CAPABILITIES_RESPONSE, with
      RegulatoryCapabilities.UHFBandCapabilities.FrequencyInformation = {"Hopping": True,
      "FrequencyHopTable": [{"HopTableId": 1, "NumHops": n, "Frequency": [kHz, ...]}]}
      (`decode_FrequencyInformation`, `decode_FrequencyHopTable`): the FCC channels in a
      pseudo-random order, as readers hop them.
    - `add_state_callback(state, cb)`: cb(client, state) on entering a state
      (`_on_llrp_state_changed`); inventory starts (STATE_INVENTORYING) unless `starts` is off.
    - `add_tag_report_callback(cb)`: cb(client, [TagReportData dicts]) with 'EPC' (hexlified
      bytes, `decode_EPC96`), 'ChannelIndex' (1-based into the hop table), 'LastSeenTimestampUTC'
      (µs, the reader's clock: `lag` s behind the host's), 'ImpinjRFPhaseAngle' (0-4095),
      'ImpinjPeakRSSI' (dBm × 100).
    - The reader hops along its table every `hop_reports` report rounds (one per 2 ms, counted
      rather than timed, so a loaded test machine skips no channel); the tag's phase on a channel is
      2π f d / c + that channel's `offsets` (cables, the reader's chain) + a random π (the
      tag's two states) + noise; a second tag answers at 3 m unless the reader filters it.
    """

    def __init__(self, round_trip, channels=50, offsets=None, hop_reports=3, noise=0.05,
                 starts=True, seed=0):
        self.rng = np.random.default_rng(seed)
        self.table = self.rng.permutation(FCC_CHANNELS)[:channels]
        self.offsets = np.zeros(channels) if offsets is None else np.asarray(offsets)
        self.d, self.hop_reports, self.noise, self.starts = round_trip, hop_reports, noise, \
            starts
        self.lag, self.seen = 0.0, {}

    def report(self, epc, d, k):
        f = self.table[k]
        phi = (2 * np.pi * f * d / C + self.offsets[k] + np.pi * self.rng.integers(0, 2)
               + self.noise * self.rng.normal()) % (2 * np.pi)
        return {"EPC": epc.encode(), "ChannelIndex": k + 1,
                "ImpinjRFPhaseAngle": int(phi / (2 * np.pi) * 4096) % 4096,
                "ImpinjPeakRSSI": -5500, "AntennaID": 1,
                "LastSeenTimestampUTC": int((time.time() - self.lag) * 1e6)}

    def install(self, monkeypatch, target, other="e28011606000020800000000"):
        reader = self

        class LLRPReaderState:
            STATE_CONNECTED, STATE_INVENTORYING = 3, 18

        class LLRPReaderConfig:
            def __init__(self, d):
                reader.seen["config"] = d

        class LLRPReaderClient:
            def __init__(self, host, port, config, timeout=5.0):
                self.callbacks, self.states, self.stop = [], {}, threading.Event()
                self.llrp = types.SimpleNamespace(state=1, capabilities={})

            def add_tag_report_callback(self, cb):
                self.callbacks.append(cb)

            def add_state_callback(self, state, cb):
                self.states.setdefault(state, []).append(cb)

            def connect(self):
                def loop():
                    self.llrp.state = LLRPReaderState.STATE_CONNECTED
                    self.llrp.capabilities = {"RegulatoryCapabilities": {"UHFBandCapabilities": {
                        "FrequencyInformation": {"Hopping": True, "FrequencyHopTable": [
                            {"HopTableId": 1, "NumHops": len(reader.table),
                             "Frequency": [int(f / 1e3) for f in reader.table]}]}}}}
                    if not reader.starts:
                        return
                    self.llrp.state = LLRPReaderState.STATE_INVENTORYING
                    for cb in self.states.get(self.llrp.state, []):
                        cb(self, self.llrp.state)
                    rounds = 0
                    while not self.stop.wait(0.002):
                        k = rounds // reader.hop_reports % len(reader.table)
                        rounds += 1
                        for cb in self.callbacks:
                            cb(self, [reader.report(target, reader.d, k),
                                      reader.report(other, 3.0, k)])
                threading.Thread(target=loop, daemon=True).start()

            def disconnect(self, timeout=0):
                self.stop.set()

        llrp = types.SimpleNamespace(LLRPReaderClient=LLRPReaderClient,
                                     LLRPReaderConfig=LLRPReaderConfig,
                                     LLRPReaderState=LLRPReaderState)
        monkeypatch.setitem(sys.modules, "sllurp", types.SimpleNamespace(llrp=llrp))
        monkeypatch.setitem(sys.modules, "sllurp.llrp", llrp)


TARGET_EPC = "e2801160600002084a3f1a2b"


@pytest.fixture
def reader_port():
    """A listening socket standing for the reader's LLRP port (the reachability probe)."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        yield listener.getsockname()[1]


def _llrp_cfg(port, **more):
    return _cfg(reader_host="127.0.0.1", reader_port=port, epc=TARGET_EPC.upper(),
                llrp_dwell_s=0.2, llrp_channel_time_s=0.01, noise_floor_dbm=-80.0,
                connect_timeout_s=0.5, **more)


def _slope_sigma(noise, freqs):
    """σ of the phase-slope round trip for phase noise `noise` (doubled phases, module
    docstring of hardware/ranging.py) over the channels `freqs`."""
    return C / (4 * np.pi) * 2 * noise / (np.sqrt(len(freqs)) * np.std(freqs))


@pytest.mark.parametrize("seed", range(2))
def test_llrp_maps_channel_indices_through_the_readers_pseudo_random_hop_table(
        monkeypatch, reader_port, seed):
    from hardware.llrp_ranger import LLRPRanger
    d = np.random.default_rng(seed).uniform(0.4, 1.5)
    fake = FakeReader(d, seed=seed)
    fake.install(monkeypatch, TARGET_EPC)
    ranger = LLRPRanger(_llrp_cfg(reader_port))
    reading = ranger.read(TARGET_EPC.upper())
    ranger.close()
    assert fake.seen["config"]["tag_filter_mask"] == [TARGET_EPC]
    assert fake.seen["config"]["tag_content_selector"]["EnableLastSeenTimestamp"]
    assert ranger.dwell_s == pytest.approx(0.2)  # llrp_dwell_s: more than 9 channels of 10 ms
    assert reading.valid and reading.snr_db == pytest.approx(25.0)
    assert set(reading.frequencies) <= set(FCC_CHANNELS) and len(reading.frequencies) >= 8
    assert abs(reading.round_trip - d) < 6 * _slope_sigma(0.05, reading.frequencies)
    assert time.monotonic() - reading.stamp < 0.05


def test_llrp_phase_calibration_removes_each_channels_offset(monkeypatch, reader_port,
                                                             tmp_path):
    from hardware.llrp_ranger import LLRPRanger, calibrate_reader
    offsets = np.random.default_rng(3).normal(0.0, 0.6, 50)  # not linear in frequency
    fake = FakeReader(1.0, offsets=offsets, noise=0.005, seed=3)
    fake.install(monkeypatch, TARGET_EPC)
    table, channels = calibrate_reader(_llrp_cfg(reader_port), 1.0, tmp_path / "phase.json",
                                       dwells=4)
    assert channels == 50
    fake.d = 0.7
    ranger = LLRPRanger(_llrp_cfg(reader_port, llrp_phase_calibration=str(table)))
    calibrated = ranger.read(TARGET_EPC)
    ranger.close()
    ranger = LLRPRanger(_llrp_cfg(reader_port))
    raw = ranger.read(TARGET_EPC)
    ranger.close()
    # 6 σ of the fit (the calibration's own noise is smaller: every channel read ~12 times)
    assert calibrated.valid and abs(calibrated.round_trip - 0.7) < 6 * _slope_sigma(
        0.005, calibrated.frequencies)
    assert not raw.valid or abs(raw.round_trip - 0.7) > 0.1


@pytest.mark.parametrize("fake,message", [
    (dict(starts=False), r"inventory did not start within 0\.5 s"),
    (dict(channels=4), r"hop table 1 has 4 channels, hardware\.llrp_min_channels needs 8")])
def test_llrp_refuses_a_reader_that_cannot_range_at_connect(monkeypatch, reader_port, fake,
                                                            message):
    from hardware.llrp_ranger import LLRPRanger
    FakeReader(1.0, **fake).install(monkeypatch, TARGET_EPC)
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match=f"LLRP reader at 127.0.0.1:{reader_port}: {message}"):
        LLRPRanger(_llrp_cfg(reader_port))
    assert time.monotonic() - t0 < 1.0


def test_llrp_readings_carry_the_readers_timestamp(monkeypatch, reader_port):
    """Reports the reader delivers late (buffered) make a stale reading the runner refuses."""
    from hardware.llrp_ranger import LLRPRanger
    fake = FakeReader(0.9)
    fake.install(monkeypatch, TARGET_EPC)
    ranger = LLRPRanger(_llrp_cfg(reader_port))
    ages = []
    for lag in (0.0, 2.0):
        fake.lag = lag
        stamp = ranger.read(TARGET_EPC).stamp
        ages.append(time.monotonic() - stamp)
    ranger.close()
    assert 0.0 <= ages[0] < 0.05 and ages[1] == pytest.approx(2.0, abs=0.05)


@pytest.mark.parametrize("d,valid", [(-0.4, False), (0.0, False), (1.2, True), (3.5, False)])
def test_llrp_refuses_a_negative_or_implausible_round_trip(d, valid):
    from hardware.llrp_ranger import dwell_seconds
    assert dwell_seconds(_cfg().hardware) == pytest.approx((8 + 1) * 0.4)  # FCC: 0.4 s/channel
    from hardware.llrp_ranger import reading_from_reports
    cfg = _cfg(max_round_trip=3.0)
    freqs = np.repeat(FCC_CHANNELS[:20], 3)
    phases = (2 * np.pi * freqs * d / C) % np.pi
    r = reading_from_reports(cfg, "e2", freqs, phases, np.full(freqs.shape, -50.0), 0.0)
    assert r.valid == valid and (r.round_trip == pytest.approx(d, abs=1e-4) if valid else
                                 r.round_trip == 0.0)
    # the reading keeps every read's channel: a replay re-estimates the same round trip
    from hardware.ranging import reestimate
    again = reestimate(cfg, r)
    assert r.source == "llrp" and r.channel.shape == freqs.shape and r.hops.all()
    assert again.valid == r.valid and again.round_trip == r.round_trip


def test_bladerf_hops_and_two_state_channel_estimate():
    from hardware.bladerf_ranger import hop_frequencies, sweep_reading, tag_channel
    hops = hop_frequencies()
    assert hops[0] == 950e6 and hops[-1] <= 1200e6 and np.allclose(np.diff(hops), 27e6)
    assert len(hops) == 10
    rng = np.random.default_rng(1)
    d, leak, sigma = 1.1, 0.8 + 0.3j, 0.02
    channels, snrs = [], []
    for f in hops:
        h = 0.1 * np.exp(-2j * np.pi * f * d / C)
        states = rng.integers(0, 2, 4000)
        x = leak + states * h + sigma * (rng.normal(size=4000) + 1j * rng.normal(size=4000))
        est, snr = tag_channel(x)
        assert min(abs(est - h), abs(est + h)) < 6 * sigma / np.sqrt(1000)  # up to sign
        assert snr == pytest.approx(10 * np.log10(abs(h) ** 2 / (2 * sigma**2)), abs=0.5)
        channels.append(est)
        snrs.append(snr)
    r = sweep_reading(_cfg(), "e2", hops, np.array(channels), np.array(snrs), 3.0, 0.0)
    assert r.valid and r.round_trip == pytest.approx(d, abs=0.01)
    from hardware.ranging import reestimate
    assert r.source == "bladerf" and reestimate(_cfg(), r).round_trip == r.round_trip


# --- RealSense: a software-device recording played back through the driver ----------------------

def test_realsense_plays_back_a_software_device_recording(tmp_path):
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        pytest.skip(f"pyrealsense2 does not import here ({e}); install the [realsense] extra")
    from hardware.realsense import RealSenseCamera
    w, h, units = 64, 48, 0.001
    path = tmp_path / "depth.db3"
    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, 52.0, 51.0, 31.2, 23.9
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = \
        rs.stream.depth, 0, 0, w, h, 30, 2
    vs.fmt, vs.intrinsics = rs.format.z16, intr
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, units)
    recorder = rs.recorder(str(path), dev)
    sensor.open(profile)
    sensor.start(rs.frame_queue(10))
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 3000, (h, w)).astype(np.uint16) for _ in range(3)]
    for i, z in enumerate(images):
        f = rs.software_video_frame()
        f.pixels, f.stride, f.bpp, f.timestamp, f.frame_number = z.tobytes(), 2 * w, 2, 33.0 * i, i
        f.domain, f.profile = rs.timestamp_domain.hardware_clock, profile.as_video_stream_profile()
        sensor.on_video_frame(f)
        time.sleep(0.05)
    sensor.stop()
    sensor.close()
    del recorder
    cam = RealSenseCamera(_cfg(depth_filters=False), playback=str(path))
    i = cam.intrinsics()
    assert (i.width, i.height) == (w, h)
    assert (i.fx, i.fy, i.cx, i.cy) == pytest.approx((52.0, 51.0, 31.2, 23.9))
    for z in images:
        frame = cam.frame()
        np.testing.assert_allclose(frame.depth, z.astype(np.float64) * cam.scale, rtol=1e-6)
    assert cam.scale == pytest.approx(units)
    cam.close()


def _fake_pyrealsense2(monkeypatch, domain="global_time", age_s=0.0):
    """pyrealsense2 as librealsense's Python wrapper documents it (wrappers/python: pipeline,
    config.enable_stream(stream, width, height, format, fps), profile.get_stream(stream)
    .as_video_stream_profile().get_intrinsics(), wait_for_frames(timeout_ms), frame
    .get_timestamp() in ms and get_frame_timestamp_domain(): global_time and system_time on the
    host's clock since the epoch, hardware_clock the camera's own). Intrinsics follow the
    stream's size at the D415's 65° horizontal field of view; frames are `age_s` old."""
    seen = {"filters": []}

    class Domain:
        hardware_clock, system_time, global_time = "hardware_clock", "system_time", "global_time"

    class Frame:
        def __init__(self, w, h):
            self.w, self.h, self.t = w, h, (time.time() - age_s) * 1000.0

        def get_data(self):
            return np.full((self.h, self.w), 400, np.uint16)  # 0.4 m at 1 mm units

        def get_timestamp(self):
            return self.t if domain != "hardware_clock" else 5000.0 + 1000 * time.monotonic()

        def get_frame_timestamp_domain(self):
            return getattr(Domain, domain)

    class Pipeline:
        def start(self, config):
            w, h = config.size
            fx = w / 2 / math.tan(math.radians(32.5))
            intr = types.SimpleNamespace(width=w, height=h, fx=fx, fy=fx, ppx=w / 2, ppy=h / 2)
            stream = types.SimpleNamespace(as_video_stream_profile=lambda: types.SimpleNamespace(
                get_intrinsics=lambda: intr))
            sensor = types.SimpleNamespace(get_depth_scale=lambda: 0.001)
            device = types.SimpleNamespace(first_depth_sensor=lambda: sensor)
            self.size = (w, h)
            return types.SimpleNamespace(get_device=lambda: device, get_stream=lambda s: stream)

        def wait_for_frames(self, timeout_ms):
            return types.SimpleNamespace(get_depth_frame=lambda: Frame(*self.size))

        def stop(self):
            pass

    class Config:
        def enable_stream(self, stream, width, height, fmt, fps):
            seen["stream"] = (stream, width, height, fmt, fps)
            self.size = (width, height)

    def named_filter(name):
        return lambda: seen["filters"].append(name) or types.SimpleNamespace(
            process=lambda f: f)

    rs = types.SimpleNamespace(
        pipeline=Pipeline, config=Config, timestamp_domain=Domain,
        stream=types.SimpleNamespace(depth="depth"), format=types.SimpleNamespace(z16="z16"),
        spatial_filter=named_filter("spatial"), temporal_filter=named_filter("temporal"),
        hole_filling_filter=named_filter("hole_filling"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    return seen


@pytest.mark.parametrize("domain", ["global_time", "hardware_clock"])
def test_realsense_streams_848x480_with_no_pose_mixing_filters_and_frame_timestamps(
        monkeypatch, domain):
    from hardware.realsense import RealSenseCamera
    seen = _fake_pyrealsense2(monkeypatch, domain, age_s=1.0)
    cam = RealSenseCamera(_cfg())
    assert seen["stream"] == ("depth", 848, 480, "z16", 30) and seen["filters"] == []
    frame = cam.frame()
    np.testing.assert_allclose(frame.depth, 0.4)
    age = time.monotonic() - frame.stamp
    # the frame is 1 s old by the device's global clock; by the hardware clock it is fresh
    assert 0.5 < age < 1.5 if domain == "global_time" else age < 0.5
    assert RealSenseCamera(_cfg(depth_filters=True)) and seen["filters"] == ["spatial"]


def test_realsense_refuses_a_stream_too_coarse_to_see_the_pile(monkeypatch):
    from hardware.realsense import RealSenseCamera
    _fake_pyrealsense2(monkeypatch)
    with pytest.raises(HardwareError, match=r"RealSense D415 at USB serial any: at 1280x720 "
                       r"\(fx 1005 px\) the nearest depth is 0\.44 m, beyond "
                       r"hardware\.camera_near_m = 0\.3 m"):
        RealSenseCamera(_cfg(camera_width=1280, camera_height=720))


# --- Hand-eye calibration -----------------------------------------------------------------------

def _hand_eye_poses(rng, x_rot, x_t, n=12, tilt=0.4, yaw_only=False):
    """Flange-in-base and board-in-camera pose pairs of a board fixed on the table, seen
    through a camera at (x_rot, x_t) in the flange: board in camera = X⁻¹ · G⁻¹ · board."""
    board = (Rotation.from_rotvec(rng.normal(scale=0.2, size=3)), np.array([0.5, 0.1, 0.0]))
    poses = []
    for _ in range(n):
        turn = [0.0, 0.0, rng.normal(scale=tilt)] if yaw_only else rng.normal(scale=tilt, size=3)
        g_rot = Rotation.from_rotvec(turn) * Rotation.from_euler("x", 180, degrees=True)
        g_t = np.array([0.5, 0.1, 0.45]) + rng.normal(scale=0.05, size=3)
        cam_rot = x_rot.inv() * g_rot.inv() * board[0]
        cam_t = x_rot.inv().apply(g_rot.inv().apply(board[1] - g_t) - x_t)
        poses.append({"flange_in_base": {"position": g_t.tolist(),
                                         "rotation": g_rot.as_matrix().tolist()},
                      "target_in_camera": {"position": cam_t.tolist(),
                                           "rotation": cam_rot.as_matrix().tolist()}})
    return poses


def _swing_twist(rot: Rotation) -> tuple[float, float]:
    """(twist about z, tilt of z) in degrees: the shortest turn taking z to rot·z, then the
    rest, which turns about z (an independent scipy reference for roll_and_tilt)."""
    z = rot.apply([0.0, 0.0, 1.0])
    axis = np.cross([0.0, 0.0, 1.0], z)
    tilt = math.atan2(np.linalg.norm(axis), z[2])
    swing = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-15) * tilt)
    twist = (swing.inv() * rot).as_rotvec()
    return math.degrees(twist[2]), math.degrees(tilt)


@pytest.mark.parametrize("seed", range(6))
def test_camera_roll_is_told_apart_from_its_tilt(seed):
    from hardware.calibrate import roll_and_tilt
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec([*rng.normal(scale=0.05, size=2), 0.0]) * Rotation.from_euler(
        "z", rng.uniform(-20, 20), degrees=True)
    assert roll_and_tilt(rot.as_matrix()) == pytest.approx(_swing_twist(rot), abs=1e-6)


def test_calibrate_refuses_a_yaw_only_pose_set(tmp_path):
    from hardware.calibrate import run_calibration
    src = tmp_path / "poses.json"
    poses = _hand_eye_poses(np.random.default_rng(0), Rotation.identity(),
                            np.array([0.05, 0.0, 0.03]), yaw_only=True)
    src.write_text(json.dumps({"poses": poses}))
    with pytest.raises(ValueError, match=r"nearly degenerate: the flange turned about one axis "
                       r"only \(conditioning 0\.0\d\d < 0\.2\)"):
        run_calibration(src, tmp_path / "wrist.yaml")


@pytest.mark.parametrize("seed", range(3))
def test_calibrate_recovers_the_camera_offset_from_synthetic_poses(tmp_path, seed):
    pytest.importorskip("cv2", reason="rfusion calibrate needs the [calibrate] extra")
    import yaml

    from hardware.calibrate import run_calibration
    rng = np.random.default_rng(seed)
    x_rot = Rotation.from_rotvec(rng.normal(scale=0.03, size=3))   # camera in flange, ~2°
    x_t = rng.uniform(-0.08, 0.08, 3)
    poses = _hand_eye_poses(rng, x_rot, x_t)
    src = tmp_path / "poses.json"
    src.write_text(json.dumps({"poses": poses}))
    cal, out = run_calibration(src, tmp_path / "wrist.yaml", wrist=WristConfig())
    # the wrist frame is the flange turned half a turn about x
    np.testing.assert_allclose(cal.camera_offset, x_t * [1, -1, -1], atol=1e-6)
    assert (cal.roll_deg, cal.tilt_deg) == pytest.approx(_swing_twist(x_rot), abs=1e-4)
    assert cal.residual_m < 1e-6 and cal.residual_deg < 1e-4 and cal.conditioning > 0.2
    written = config_from_dict(yaml.safe_load(out.read_text())).wrist  # a valid config section
    np.testing.assert_allclose(written.camera_offset, cal.camera_offset, atol=1e-5)
    assert written.tx_offset == WristConfig().tx_offset
    poses[0]["target_in_camera"]["position"][0] += 0.005  # one board detection 5 mm off
    src.write_text(json.dumps({"poses": poses}))
    assert run_calibration(src, tmp_path / "wrist.yaml")[0].residual_m > 0.001
    with pytest.raises(ValueError, match=r"poses\[0\]\.flange_in_base"):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({"poses": [{"flange_in_base": {"position": [0, 0]}}] * 3}))
        run_calibration(bad, tmp_path / "x.yaml")


def test_the_calibration_commands_print_the_end_stops_and_write_the_phase_table(
        monkeypatch, reader_port, tmp_path, capsys):
    from rfusion_cli import main
    fake = FakeRobotiq(stops=(5, 231))
    assert main(["calibrate-gripper", "--set", "hardware.gripper_host=127.0.0.1", "--set",
                 f"hardware.gripper_port={fake.server.port}"]) == 0
    assert "open POS 5, closed POS 231" in capsys.readouterr().out
    fake.server.close()
    FakeReader(0.8, channels=12, seed=4).install(monkeypatch, TARGET_EPC)
    table = tmp_path / "phase.json"
    args = ["calibrate-llrp", "--round-trip", "0.8", "--dwells", "3", "--out", str(table)]
    for k, v in (("reader_host", "127.0.0.1"), ("reader_port", reader_port),
                 ("epc", TARGET_EPC), ("llrp_channel_time_s", 0.01), ("llrp_dwell_s", 0.1)):
        args += ["--set", f"hardware.{k}={v}"]
    assert main(args) == 0
    assert f"wrote {table}: phase offsets of 12 channels" in capsys.readouterr().out
    assert len(json.loads(table.read_text())["offsets_rad"]) == 12
