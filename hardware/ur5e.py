"""UR5e through ur-rtde (RTDE control and receive interfaces; `pip install -e '.[ur]'`).

World poses (docs/architecture.md §2) are turned into base-frame flange poses with
`hardware.world_in_base` and `hardware.world_yaw_deg`; the TCP is the flange (the wrist frame of the
hand-eye offsets, turned half a turn about x). `setTcp` and `setWatchdog` must succeed at connect.

Time. Every pose and safety state is stamped with the controller's own RTDE `timestamp` (time
since the controller started), mapped to this host's `time.monotonic()` (`DeviceClock`): a
stream that stops advancing yields readings that age, and the runner's staleness check
(`hardware.max_staleness_s`) refuses them.

Moves. Before every move the safety mode must be normal and the target within the controller's
safety limits. `moveL` is sent asynchronously; the move counts as started only once the async
operation status (`getAsyncOperationProgressEx`, ur_rtde's `AsyncOperationStatus`: its
`operationId` increments whenever an async operation starts) shows a new operation, within
`START_TIMEOUT_S`; it is done when that operation no longer runs and the flange is within
`hardware.arrive_tolerance` of the target. During a move a safety mode other than normal or
reduced stops it and raises ProtectiveStop; a stream whose timestamp stops advancing for
`hardware.max_staleness_s` stops it and raises StaleData; a move longer than
`hardware.move_timeout_s` is stopped and raises DeviceTimeout; `stop()` or `close()` cancels the
polling of a move in flight (it returns, sending nothing more).

Links. ur_rtde reconnects a dropped RTDE link on its own and re-uploads its control script,
which would leave the arm running without the watchdog set here. Any moment either interface
reports `isConnected()` False is therefore a fault: it is latched, the watchdog is no longer
kicked (so the controller halts the arm), and every later call raises. The controller's own
watchdog (`setWatchdog(hardware.rtde_watchdog_hz)`) is kicked by a thread only while the
receive stream advances and the link has never dropped.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from hardware.interfaces import (
    FLANGE_FROM_WRIST,
    DeviceClock,
    DeviceTimeout,
    HardwareError,
    Pose,
    ProtectiveStop,
    SafetyLimit,
    SafetyState,
    StaleData,
    probe,
)
from rfusion_jax.config import Config

SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY",
                5: "SAFEGUARD_STOP", 6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP",
                8: "VIOLATION", 9: "FAULT", 10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE",
                12: "AUTOMATIC_MODE_SAFEGUARD_STOP", 13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
OK_MODES = (1, 2)
POLL_S = 0.005
START_TIMEOUT_S = 1.0  # the control script picks up a command within a few 2 ms cycles
STOP_DECELERATION = 2.0  # m/s², stopL's deceleration when a move is aborted


def rotvec_to_matrix(r) -> np.ndarray:
    """Rodrigues: the rotation of axis-angle vector `r` (UR pose convention)."""
    r = np.asarray(r, np.float64)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def matrix_to_rotvec(m) -> np.ndarray:
    """Inverse of `rotvec_to_matrix`, including rotations by π."""
    m = np.asarray(m, np.float64)
    cos = max(-1.0, min(1.0, (np.trace(m) - 1.0) / 2.0))
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    if math.pi - theta < 1e-6:  # sin θ ≈ 0: the axis from the symmetric part
        k = np.sqrt(np.maximum((np.diag(m) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(k))
        k[i] = math.sqrt(max((m[i, i] + 1.0) / 2.0, 0.0))
        for j in range(3):
            if j != i:
                k[j] = (m[i, j] + m[j, i]) / (4.0 * k[i])
        return theta * k / np.linalg.norm(k)
    axis = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return theta * axis / (2.0 * math.sin(theta))


class UR5eArm:
    """The `Arm` Protocol on ur-rtde."""

    name = "UR5e arm"

    def __init__(self, cfg: Config):
        hw = self.hw = cfg.hardware
        self.address = f"{hw.host}:{hw.rtde_port}"
        probe(self.name, hw.host, hw.rtde_port, hw.connect_timeout_s)
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            raise ImportError("the UR5e driver needs ur-rtde: pip install -e '.[ur]'") from None
        try:
            self._recv = rtde_receive.RTDEReceiveInterface(hw.host)
            self._ctrl = rtde_control.RTDEControlInterface(hw.host)
        except RuntimeError as e:
            raise HardwareError(self.name, self.address, f"RTDE connection failed: {e}") from None
        yaw = math.radians(hw.world_yaw_deg)
        self._r = np.array([[math.cos(yaw), -math.sin(yaw), 0.0],
                            [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        self._t = np.asarray(hw.world_in_base, np.float64)
        self._lock = threading.Lock()  # the control interface is shared with the kicker
        self._fault: str | None = None
        self._closed, self._cancel = threading.Event(), threading.Event()
        self._clock = DeviceClock()  # the RTDE timestamp on this host's clock
        for method, arg in (("setTcp", [0.0] * 6), ("setWatchdog", hw.rtde_watchdog_hz)):
            if not self._control(method, arg):
                raise HardwareError(self.name, self.address, f"{method}({arg}) was refused; "
                                    "is the RTDE control script running?")
        self._kicker = threading.Thread(target=self._kick, daemon=True, name="ur5e-watchdog")
        self._kicker.start()

    def _control(self, method: str, *args):
        with self._lock:
            return getattr(self._ctrl, method)(*args)

    def _check_link(self) -> None:
        """Raises (and latches) a fault once either RTDE interface has reported a dropped link."""
        if self._fault is None and not (self._recv.isConnected() and self._control("isConnected")):
            self._fault = ("the RTDE link dropped; ur_rtde's reconnect would leave the arm "
                           "without its watchdog, so the session stops (restart it)")
        if self._fault is not None:
            raise HardwareError(self.name, self.address, self._fault)

    def _stamp(self) -> float:
        """The receive stream's RTDE timestamp as host `time.monotonic()` (module docstring)."""
        self._check_link()
        ts = float(self._recv.getTimestamp())
        self._clock.observe(ts)
        return self._clock.host(ts)

    def _kick(self) -> None:
        """Kicks the controller's watchdog while the receive stream advances and the link has
        never dropped."""
        while not self._closed.wait(0.25 / self.hw.rtde_watchdog_hz):
            try:
                if time.monotonic() - self._stamp() <= self.hw.max_staleness_s:
                    self._control("kickWatchdog")
            except Exception:  # a dead or dropped link: stop kicking, the controller halts
                return

    # --- frames ---------------------------------------------------------------------------------

    def _to_base(self, position, rotation) -> list[float]:
        p = self._r @ np.asarray(position, np.float64) + self._t
        m = self._r @ np.asarray(rotation, np.float64) @ FLANGE_FROM_WRIST
        return [*p.tolist(), *matrix_to_rotvec(m).tolist()]

    def _from_base(self, pose) -> tuple[np.ndarray, np.ndarray]:
        pose = np.asarray(pose, np.float64)
        position = self._r.T @ (pose[:3] - self._t)
        rotation = self._r.T @ rotvec_to_matrix(pose[3:]) @ FLANGE_FROM_WRIST
        return position, rotation

    # --- the Arm Protocol -----------------------------------------------------------------------

    def tool_pose(self) -> Pose:
        stamp = self._stamp()
        position, rotation = self._from_base(self._recv.getActualTCPPose())
        return Pose(position, rotation, stamp)

    def safety_state(self) -> SafetyState:
        stamp = self._stamp()
        mode = int(self._recv.getSafetyMode())
        return SafetyState(SAFETY_MODES.get(mode, f"MODE_{mode}"), mode in OK_MODES, stamp)

    def _halt(self) -> None:
        if self._closed.is_set():
            return
        try:
            self._control("stopL", STOP_DECELERATION)
        except Exception:  # reported by the caller's error; the controller stops on its own
            pass

    def _fail(self, cls, why: str):
        """Stops the arm, then returns the error `cls` naming the arm."""
        self._halt()
        return cls(self.name, self.address, why)

    def _operation(self) -> tuple[int, bool]:
        """(operation id, running) of the controller's async operation status."""
        status = self._control("getAsyncOperationProgressEx")
        return int(status.operationId()), bool(status.isAsyncOperationRunning())

    def move_linear(self, position, rotation, speed: float, acceleration: float) -> None:
        hw = self.hw
        self._cancel.clear()
        state = self.safety_state()
        if not state.ok:
            raise ProtectiveStop(self.name, self.address, f"safety mode {state.mode}; clear it "
                                 "on the teach pendant before moving")
        target = self._to_base(position, rotation)
        if not self._control("isPoseWithinSafetyLimits", target):
            raise SafetyLimit(self.name, self.address, f"base pose {np.round(target, 4).tolist()}"
                              " is outside the controller's safety limits")
        before, _ = self._operation()
        if not self._control("moveL", target, float(speed), float(acceleration), True):
            raise HardwareError(self.name, self.address, "moveL was refused (is the RTDE "
                                "control script running?)")
        start = time.monotonic()
        started = False
        goal = np.asarray(target[:3])
        where = f"the move to {np.round(np.asarray(position), 3).tolist()} (world)"
        while True:
            time.sleep(POLL_S)
            if self._cancel.is_set():
                return  # stop() or close() took over; nothing more is sent from here
            now = time.monotonic()
            try:
                stamp = self._stamp()
            except HardwareError as e:
                raise self._fail(HardwareError, f"{e.why} during {where}") from None
            self._check_moving_mode(where)
            if now - stamp > hw.max_staleness_s:
                raise self._fail(StaleData, f"the RTDE stream stalled for {now - stamp:.2f} s "
                                 f"during {where} (limit hardware.max_staleness_s = "
                                 f"{hw.max_staleness_s:g} s)")
            op, running = self._operation()
            started = started or op != before
            if not started and now - start > START_TIMEOUT_S:
                raise self._fail(HardwareError, f"the controller did not start {where} within "
                                 f"{START_TIMEOUT_S:g} s (async operation id stayed {before})")
            if started and not running and np.linalg.norm(
                    np.asarray(self._recv.getActualTCPPose())[:3] - goal) <= hw.arrive_tolerance:
                # a stop that ended the move after the mode was read above (a turn in place
                # ends where it began) must not read as an arrival
                self._check_moving_mode(where)
                return
            if now - start > hw.move_timeout_s:
                raise self._fail(DeviceTimeout, f"{where} did not finish within "
                                 f"hardware.move_timeout_s = {hw.move_timeout_s:g} s")

    def _check_moving_mode(self, where: str) -> None:
        mode = int(self._recv.getSafetyMode())
        if mode not in OK_MODES:
            raise self._fail(ProtectiveStop, f"safety mode {SAFETY_MODES.get(mode, mode)} "
                             f"during {where}")

    def stop(self) -> None:
        """Stops the arm and cancels the polling of a move in flight."""
        self._cancel.set()
        self._control("stopL", STOP_DECELERATION)

    def close(self) -> None:
        self._cancel.set()
        self._closed.set()
        for fn in (self._ctrl.stopScript, self._ctrl.disconnect, self._recv.disconnect):
            try:
                fn()
            except Exception:  # closing is best effort
                pass
