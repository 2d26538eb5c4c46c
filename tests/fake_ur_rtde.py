"""ur_rtde's Python modules `rtde_control` and `rtde_receive`, in process: a UR controller whose
moves finish at once and which records every command it receives, for driving the UR5e driver
(hardware/ur5e.py) in property tests without sockets or waiting.

The interfaces follow ur_rtde 1.6 as it declares them (include/ur_rtde/rtde_control_interface.h
and rtde_receive_interface.h; the Python bindings keep the names, argument order and defaults):

- `RTDEControlInterface(hostname, frequency=-1.0, flags=FLAGS_DEFAULT, ur_cap_port=50002,
  rt_priority=0)`; `moveL(pose, speed=0.25, acceleration=1.2, asynchronous=False) -> bool`
  with `pose` = [x, y, z, rx, ry, rz] the TCP in the base frame (m, axis-angle rad), `speed`
  the tool speed (m/s), `acceleration` the tool acceleration (m/s²); `stopL(a=10.0,
  asynchronous=False)`; `setTcp(tcp_offset) -> bool`; `setWatchdog(min_frequency=10.0) ->
  bool`; `kickWatchdog() -> bool`; `isPoseWithinSafetyLimits(pose) -> bool`;
  `getAsyncOperationProgressEx() -> AsyncOperationStatus` (the status word: operation id in
  bits 24-30, incremented whenever an async operation starts; running flag in bit 15);
  `isConnected()`, `stopScript()`, `disconnect()`.
- `RTDEReceiveInterface(hostname, frequency=-1.0, variables=[])`: `getActualTCPPose()` (the
  TCP in the base frame, as moveL takes it), `getSafetyMode()` (1 normal, 2 reduced, 3
  protective stop, ...), `getTimestamp()` (s since the controller started), `isConnected()`,
  `disconnect()`.

Any other method of either interface (another motion command such as `moveJ`, `speedL` or
`servoL`) is recorded under its name and refused, so a test sees it.
"""

from __future__ import annotations

import threading
import time
import types
from collections.abc import Callable

import numpy as np

FLAGS_DEFAULT = 0x01
NORMAL, PROTECTIVE_STOP = 1, 3


class Controller:
    """The controller both interfaces talk to. `commands`: every call as (method, args);
    `on_move(pose)` is told each base-frame pose a move ends at; `protective_stop_at` makes the
    safety mode go to PROTECTIVE_STOP (and the move stop) at that move (0-based)."""

    def __init__(self, base_pose, on_move: Callable[[np.ndarray], None] = lambda pose: None,
                 protective_stop_at: int | None = None):
        self.pose = np.asarray(base_pose, np.float64)
        self.on_move, self.protective_stop_at = on_move, protective_stop_at
        self.mode, self.op_id, self.moves = NORMAL, 0, 0
        self.commands: list[tuple[str, tuple]] = []
        self.t0 = time.monotonic()
        self.lock = threading.Lock()

    def record(self, method: str, *args) -> None:
        with self.lock:
            self.commands.append((method, args))

    def moves_received(self) -> list[tuple[np.ndarray, float, float, bool]]:
        """(pose, speed, acceleration, asynchronous) of every moveL, in order."""
        return [(np.asarray(a[0], np.float64), *a[1:]) for m, a in self.commands if m == "moveL"]

    def unexpected(self) -> list[str]:
        """The methods called that ur_rtde has but this controller refuses (other motions)."""
        return [m for m, _ in self.commands if m not in KNOWN]

    def move(self, pose, speed, acceleration, asynchronous) -> bool:
        with self.lock:
            if self.mode != NORMAL:
                return False  # the control script refuses motion while stopped
            self.op_id = (self.op_id + 1) % 128
            if self.moves == self.protective_stop_at:
                self.mode = PROTECTIVE_STOP  # stopped where it was
            else:
                self.pose = np.asarray(pose, np.float64)
            self.moves += 1
            pose = self.pose.copy()
        self.on_move(pose)
        return True


class _Interface:
    def __init__(self, controller: Controller, hostname: str):
        self._c, self.hostname = controller, hostname

    def isConnected(self) -> bool:
        self._c.record("isConnected")
        return True

    def disconnect(self) -> None:
        self._c.record("disconnect")

    def __getattr__(self, name: str):
        def refused(*args, **kwargs):
            self._c.record(name, *args)
            raise RuntimeError(f"fake ur_rtde: {name} is not a command this controller takes")
        return refused


class RTDEControlInterface(_Interface):
    def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False) -> bool:
        self._c.record("moveL", list(pose), speed, acceleration, asynchronous)
        return self._c.move(pose, speed, acceleration, asynchronous)

    def stopL(self, a=10.0, asynchronous=False) -> None:
        self._c.record("stopL", a, asynchronous)

    def setTcp(self, tcp_offset) -> bool:
        self._c.record("setTcp", list(tcp_offset))
        return True

    def setWatchdog(self, min_frequency=10.0) -> bool:
        self._c.record("setWatchdog", min_frequency)
        return True

    def kickWatchdog(self) -> bool:
        return True  # 40 times a second: not recorded

    def isPoseWithinSafetyLimits(self, pose) -> bool:
        self._c.record("isPoseWithinSafetyLimits", list(pose))
        return True

    def getAsyncOperationProgressEx(self):
        with self._c.lock:
            return AsyncOperationStatus(self._c.op_id << 24)  # finished at once: not running

    def stopScript(self) -> None:
        self._c.record("stopScript")


class RTDEReceiveInterface(_Interface):
    def getActualTCPPose(self) -> list[float]:
        with self._c.lock:
            return self._c.pose.tolist()

    def getSafetyMode(self) -> int:
        return self._c.mode

    def getTimestamp(self) -> float:
        return round((time.monotonic() - self._c.t0) * 500) / 500  # the 500 Hz frame clock


class AsyncOperationStatus:
    """ur_rtde's view of the async status word (rtde_control_interface.h)."""

    def __init__(self, value: int = 0):
        self.status = value

    def isAsyncOperationRunning(self) -> bool:
        return bool(self.status & 0x8000)

    def operationId(self) -> int:
        return (self.status >> 24) & 0x7F


KNOWN = {"moveL", "stopL", "setTcp", "setWatchdog", "isPoseWithinSafetyLimits", "stopScript",
         "isConnected", "disconnect"}


def modules(controller: Controller) -> dict[str, types.SimpleNamespace]:
    """{'rtde_control': ..., 'rtde_receive': ...} talking to `controller`, for sys.modules."""
    return {
        "rtde_control": types.SimpleNamespace(
            RTDEControlInterface=lambda hostname, *a, **k: RTDEControlInterface(controller,
                                                                                hostname)),
        "rtde_receive": types.SimpleNamespace(
            RTDEReceiveInterface=lambda hostname, *a, **k: RTDEReceiveInterface(controller,
                                                                                hostname))}
