"""Robotiq 2F-85 through the URCap's ASCII socket (port 63352 on the UR controller).

The wire protocol, as ur_rtde's clients speak it (`doc/_static/robotiq_gripper.py`
`_set_vars`/`_get_var`/`_is_ack`, `src/robotiq_gripper.cpp` `setVars`/`getVar`) and as
Robotiq's URScript reads it (`rq_set_var`: `socket_read_byte_list(3)`):

- `SET VAR value [VAR value ...]\\n` is answered by exactly the three bytes `ack`, no newline;
- `GET VAR\\n` is answered by `VAR value` in one message (a trailing newline is tolerated);
  `VAR ?` means the gripper cannot be read (e.g. an emergency stop).

Variables: ACT (activate), GTO (go to the requested position; 0 stops), POS (position, 0
open .. 255 closed), PRE (the requested position, echoed), SPE (speed), FOR (force), OBJ (0
moving, 1 stopped on an object while opening, 2 while closing, 3 at the requested position or
its end stop), STA (0 reset, 1 activating, 3 active), FLT (fault code, 0 none).

The 2F-85 stops short of POS 0 and 255: its open and closed end stops are measured once
(`calibrate`, ur_rtde's `auto_calibrate`: open, close on nothing, open, reading POS at each end
stop) and stored as `hardware.gripper_open_pos` / `gripper_closed_pos`; the opening is linear
in POS between them, `hardware.gripper_stroke` at the open stop and 0 at the closed one.

Every call has one deadline for all its exchanges and waits (a fraction `CALL_BUDGET` of
`hardware.call_timeout_s`, so the driver names what it was waiting for before the runner's
watchdog fires); a call that fails while the fingers may move stops them (`SET GTO 0`).
"""

from __future__ import annotations

import re
import socket
import threading
import time

from hardware.interfaces import DeviceTimeout, DeviceUnreachable, HardwareError
from rfusion_jax.config import Config

POLL_S = 0.01
CALL_BUDGET = 0.9     # of hardware.call_timeout_s: one call's exchanges and waits together
STOP_BUDGET_S = 0.5   # the stop after a failed call
ACK = b"ack"
_GET_REPLY = re.compile(rb"\s*([A-Z]{3}) (\S+)(?:\s|$)")


def pos_to_width(pos: int, open_pos: int, closed_pos: int, stroke: float) -> float:
    """The opening (m) at POS `pos`: `stroke` at the open stop, 0 at the closed one."""
    frac = (closed_pos - pos) / (closed_pos - open_pos)
    return stroke * min(1.0, max(0.0, frac))


def width_to_pos(width: float, open_pos: int, closed_pos: int, stroke: float) -> int:
    """The POS request for an opening of `width` m (clipped to the stroke)."""
    frac = min(max(width, 0.0), stroke) / stroke
    return int(round(closed_pos - frac * (closed_pos - open_pos)))


class RobotiqGripper:
    """The `Gripper` Protocol on the URCap socket."""

    name = "Robotiq 2F-85"

    def __init__(self, cfg: Config):
        hw = cfg.hardware
        self.host, self.port = hw.gripper_host or hw.host, hw.gripper_port
        self.address = f"{self.host}:{self.port}"
        self.stroke, self.speed, self.force = hw.gripper_stroke, hw.gripper_speed, hw.gripper_force
        self.open_pos, self.closed_pos = hw.gripper_open_pos, hw.gripper_closed_pos
        self.budget = CALL_BUDGET * hw.call_timeout_s
        self._lock = threading.Lock()
        try:
            self._sock = socket.create_connection((self.host, self.port),
                                                  timeout=hw.connect_timeout_s)
        except OSError as e:
            why = f"no answer within {hw.connect_timeout_s:g} s" if isinstance(
                e, TimeoutError) else (e.strerror or str(e))
            raise DeviceUnreachable(self.name, self.address, f"unreachable ({why}); is the URCap "
                                    "installed and the gripper powered?") from None
        self._buffer = b""

    # --- the protocol ---------------------------------------------------------------------------

    def _deadline(self, budget: float | None = None) -> float:
        return time.monotonic() + (self.budget if budget is None else budget)

    def _exchange(self, line: str, complete, deadline: float):
        """Sends `line` and reads until `complete(buffer)` returns (reply, rest) or None."""
        with self._lock:
            try:
                self._sock.sendall(line.encode("ascii") + b"\n")
                while (done := complete(self._buffer)) is None:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError
                    self._sock.settimeout(left)
                    chunk = self._sock.recv(1024)
                    if not chunk:
                        raise HardwareError(self.name, self.address, f"closed the connection "
                                            f"after '{line}'")
                    self._buffer += chunk
            except TimeoutError:
                raise DeviceTimeout(self.name, self.address, f"no complete answer to '{line}' "
                                    f"in time (got {self._buffer!r})") from None
            except OSError as e:
                raise HardwareError(self.name, self.address, f"'{line}' failed: {e}") from None
            reply, self._buffer = done
        return reply

    def set(self, deadline: float | None = None, **values: int) -> None:
        """One `SET` of several variables, e.g. set(POS=255, SPE=128, FOR=64, GTO=1)."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())

        def three_bytes(buf: bytes):
            buf = buf.lstrip()  # a newline left by an earlier GET reply
            return (buf[:3], buf[3:]) if len(buf) >= 3 else None

        reply = self._exchange(line, three_bytes, deadline or self._deadline())
        if reply != ACK:
            raise HardwareError(self.name, self.address, f"'{line}' answered {reply!r}, "
                                "expected b'ack'")

    def get(self, var: str, deadline: float | None = None) -> int:
        """The value of `var` from a `GET`."""
        def one_reply(buf: bytes):
            m = _GET_REPLY.match(buf)
            return ((m.group(1).decode(), m.group(2).decode()), buf[m.end():]) if m else None

        name, value = self._exchange(f"GET {var}", one_reply, deadline or self._deadline())
        if name != var:
            raise HardwareError(self.name, self.address, f"'GET {var}' answered for {name}")
        if value == "?":
            raise HardwareError(self.name, self.address, f"GET {var} answered '?': the gripper "
                                "cannot be read (emergency stop?)")
        if not value.lstrip("-").isdigit():
            raise HardwareError(self.name, self.address, f"GET {var} answered value {value!r}, "
                                "expected an integer")
        return int(value)

    def _wait(self, what: str, var: str, done, deadline: float) -> int:
        """Polls `var` (and FLT) until `done(value)`; returns that value."""
        while True:
            fault = self.get("FLT", deadline)
            if fault:
                raise HardwareError(self.name, self.address, f"fault FLT {fault} while {what}")
            value = self.get(var, deadline)
            if done(value):
                return value
            if time.monotonic() + POLL_S > deadline:
                raise DeviceTimeout(self.name, self.address, f"still {what} after "
                                    f"{self.budget:g} s")
            time.sleep(POLL_S)

    def _go(self, position: int, deadline: float) -> tuple[int, int]:
        """Requests POS `position`, waits until the fingers stop; returns (POS, OBJ). On any
        failure the fingers are stopped before the error is raised."""
        position = max(0, min(255, int(position)))
        try:
            self.set(deadline, POS=position, SPE=self.speed, FOR=self.force, GTO=1)
            self._wait("taking the request", "PRE", lambda v: v == position, deadline)
            obj = self._wait("moving", "OBJ", lambda v: v != 0, deadline)
            return self.get("POS", deadline), obj
        except HardwareError as e:
            raise type(e)(self.name, self.address, f"{e.why}; {self._stop_note()}") from None

    def _stop_note(self) -> str:
        try:
            self.stop()
            return "the fingers were stopped (GTO 0)"
        except HardwareError as e:
            return f"stopping the fingers FAILED too ({e.why})"

    # --- the Gripper Protocol -------------------------------------------------------------------

    def activate(self) -> None:
        """Activates (a reset first unless already active) and waits for STA 3."""
        deadline = self._deadline()
        if self.get("STA", deadline) == 3:
            return
        self.set(deadline, ACT=0)
        self._wait("resetting", "STA", lambda v: v == 0, deadline)
        self.set(deadline, ACT=1)
        self._wait("activating", "STA", lambda v: v == 3, deadline)

    def calibrate(self) -> tuple[int, int]:
        """(open POS, closed POS) of the fingers' end stops: open, close on nothing, open
        (ur_rtde's `auto_calibrate`); refuses if anything stops the fingers on the way."""
        self.activate()
        stops = []
        for goal, end in ((0, "open"), (255, "closed"), (0, "open")):
            pos, obj = self._go(goal, self._deadline())
            if obj != 3:
                raise HardwareError(self.name, self.address, f"calibration: the fingers stopped "
                                    f"on something (OBJ {obj}) at POS {pos} on the way {end}; "
                                    "empty the gripper")
            stops.append(pos)
        if not stops[2] < stops[1]:
            raise HardwareError(self.name, self.address, f"calibration: open POS {stops[2]} is "
                                f"not below closed POS {stops[1]}")
        self.open_pos, self.closed_pos = stops[2], stops[1]
        return self.open_pos, self.closed_pos

    def open(self, width: float | None = None) -> None:
        pos = 0 if width is None else width_to_pos(width, self.open_pos, self.closed_pos,
                                                   self.stroke)
        self._go(pos, self._deadline())

    def close(self) -> None:
        self._go(255, self._deadline())

    def stop(self) -> None:
        """Stops the fingers where they are (GTO 0)."""
        self.set(self._deadline(STOP_BUDGET_S), GTO=0)

    def width(self) -> float:
        return pos_to_width(self.get("POS"), self.open_pos, self.closed_pos, self.stroke)

    def object_detected(self) -> bool:
        return self.get("OBJ") in (1, 2)

    def shutdown(self) -> None:
        self._sock.close()
