"""UR5e through ur-rtde (RTDE control and receive interfaces; `pip install -e '.[ur]'`).

World poses (DESIGN §2) are turned into base-frame flange poses with `hardware.world_in_base`
and `hardware.world_yaw_deg`; the TCP is the flange (the wrist frame of the hand-eye offsets,
turned half a turn about x). Before every move the safety mode must be normal and the target
within the controller's safety limits; during a move (asynchronous `moveL`) the driver polls the
receive stream: a safety mode other than normal or reduced (protective stop, emergency stop,
fault, ...) stops the move and raises ProtectiveStop; a stream whose timestamp stops advancing
for `hardware.max_staleness_s` stops it and raises StaleData; a move longer than
`hardware.move_timeout_s` is stopped and raises DeviceTimeout. The controller's own watchdog
(`setWatchdog(hardware.rtde_watchdog_hz)`) is kicked by a thread only while the receive stream
is alive, so the controller halts the arm if this process or its connection dies.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from hardware.interfaces import (
    FLANGE_FROM_WRIST,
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
        self._control("setTcp", [0.0] * 6)
        self._control("setWatchdog", hw.rtde_watchdog_hz)
        self._closed = threading.Event()
        self._kicker = threading.Thread(target=self._kick, daemon=True, name="ur5e-watchdog")
        self._kicker.start()

    def _control(self, method: str, *args):
        with self._lock:
            return getattr(self._ctrl, method)(*args)

    def _kick(self) -> None:
        """Kicks the controller's watchdog while the receive stream advances."""
        last, seen = None, time.monotonic()
        while not self._closed.wait(0.25 / self.hw.rtde_watchdog_hz):
            try:
                ts = self._recv.getTimestamp()
                now = time.monotonic()
                if ts != last:
                    last, seen = ts, now
                if now - seen <= self.hw.max_staleness_s:
                    self._control("kickWatchdog")
            except Exception:  # a dead connection: stop kicking, the controller halts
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
        position, rotation = self._from_base(self._recv.getActualTCPPose())
        return Pose(position, rotation, time.monotonic())

    def safety_state(self) -> SafetyState:
        mode = int(self._recv.getSafetyMode())
        return SafetyState(SAFETY_MODES.get(mode, f"MODE_{mode}"), mode in OK_MODES,
                           time.monotonic())

    def _halt(self) -> None:
        try:
            self._control("stopL", STOP_DECELERATION)
        except Exception:  # reported by the caller's error; the controller stops on its own
            pass

    def move_linear(self, position, rotation, speed: float, acceleration: float) -> None:
        hw = self.hw
        state = self.safety_state()
        if not state.ok:
            raise ProtectiveStop(self.name, self.address, f"safety mode {state.mode}; clear it "
                                 "on the teach pendant before moving")
        target = self._to_base(position, rotation)
        if not self._control("isPoseWithinSafetyLimits", target):
            raise SafetyLimit(self.name, self.address, f"base pose {np.round(target, 4).tolist()}"
                              " is outside the controller's safety limits")
        if not self._control("moveL", target, float(speed), float(acceleration), True):
            raise HardwareError(self.name, self.address, "moveL was refused (is the RTDE "
                                "control script running?)")
        start = time.monotonic()
        last_ts, seen = self._recv.getTimestamp(), start
        goal = np.asarray(target[:3])
        while True:
            time.sleep(POLL_S)
            now = time.monotonic()
            mode = int(self._recv.getSafetyMode())
            if mode not in OK_MODES:
                self._halt()
                raise ProtectiveStop(self.name, self.address, f"safety mode "
                                     f"{SAFETY_MODES.get(mode, mode)} during the move to "
                                     f"{np.round(np.asarray(position), 3).tolist()} (world)")
            ts = self._recv.getTimestamp()
            if ts != last_ts:
                last_ts, seen = ts, now
            elif now - seen > hw.max_staleness_s:
                self._halt()
                raise StaleData(self.name, self.address, f"the RTDE stream stalled for "
                                f"{now - seen:.2f} s during a move (limit "
                                f"hardware.max_staleness_s = {hw.max_staleness_s:g} s)")
            arrived = np.linalg.norm(np.asarray(self._recv.getActualTCPPose())[:3] - goal) <= \
                hw.arrive_tolerance
            if arrived and not self._control("getAsyncOperationProgressEx"
                                             ).isAsyncOperationRunning():
                return
            if now - start > hw.move_timeout_s:
                self._halt()
                raise DeviceTimeout(self.name, self.address, f"the move did not finish within "
                                    f"hardware.move_timeout_s = {hw.move_timeout_s:g} s")

    def stop(self) -> None:
        self._control("stopL", STOP_DECELERATION)

    def close(self) -> None:
        self._closed.set()
        for fn in (self._ctrl.stopScript, self._ctrl.disconnect, self._recv.disconnect):
            try:
                fn()
            except Exception:  # closing is best effort
                pass
