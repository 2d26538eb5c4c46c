"""Robotiq 2F-85 through the URCap's ASCII socket (port 63352 on the UR controller).

Requests are lines: `SET VAR value [VAR value ...]` (answered `ack`) and `GET VAR` (answered
`VAR value`). Variables: ACT (activate), GTO (go to the requested position), POS (position,
0 open .. 255 closed), PRE (the requested position, echoed), SPE (speed), FOR (force), OBJ
(0 moving, 1 stopped on an object while opening, 2 while closing, 3 at the requested
position), STA (0 reset, 1 activating, 3 active), FLT (fault code, 0 none). The opening is
taken as linear in POS over the stroke (`hardware.gripper_stroke` at POS 0).
"""

from __future__ import annotations

import socket
import threading
import time

from hardware.interfaces import DeviceTimeout, DeviceUnreachable, HardwareError
from rfusion_jax.config import Config

POLL_S = 0.01


class RobotiqGripper:
    """The `Gripper` Protocol on the URCap socket."""

    name = "Robotiq 2F-85"

    def __init__(self, cfg: Config):
        hw = cfg.hardware
        self.host, self.port = hw.gripper_host or hw.host, hw.gripper_port
        self.address = f"{self.host}:{self.port}"
        self.stroke, self.speed, self.force = hw.gripper_stroke, hw.gripper_speed, hw.gripper_force
        self.timeout = hw.call_timeout_s
        self._lock = threading.Lock()
        try:
            self._sock = socket.create_connection((self.host, self.port),
                                                  timeout=hw.connect_timeout_s)
        except OSError as e:
            why = "no answer" if isinstance(e, TimeoutError) else (e.strerror or str(e))
            raise DeviceUnreachable(self.name, self.address, f"unreachable ({why} within "
                                    f"{hw.connect_timeout_s:g} s); is the URCap installed and "
                                    "the gripper powered?") from None
        self._sock.settimeout(self.timeout)
        self._buffer = b""

    # --- the protocol ---------------------------------------------------------------------------

    def _request(self, line: str) -> str:
        with self._lock:
            try:
                self._sock.sendall(line.encode("ascii") + b"\n")
                while b"\n" not in self._buffer:
                    chunk = self._sock.recv(1024)
                    if not chunk:
                        raise HardwareError(self.name, self.address, f"closed the connection "
                                            f"after '{line}'")
                    self._buffer += chunk
            except TimeoutError:
                raise DeviceTimeout(self.name, self.address, f"no answer to '{line}' within "
                                    f"{self.timeout:g} s") from None
            except OSError as e:
                raise HardwareError(self.name, self.address, f"'{line}' failed: {e}") from None
            reply, self._buffer = self._buffer.split(b"\n", 1)
        return reply.decode("ascii", "replace").strip()

    def set(self, **values: int) -> None:
        """One `SET` of several variables, e.g. set(POS=255, SPE=128, FOR=64, GTO=1)."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())
        reply = self._request(line)
        if reply != "ack":
            raise HardwareError(self.name, self.address, f"'{line}' answered {reply!r}, "
                                "expected 'ack'")

    def get(self, var: str) -> int:
        reply = self._request(f"GET {var}")
        name, _, value = reply.partition(" ")
        if name != var or not value.strip().lstrip("-").isdigit():
            raise HardwareError(self.name, self.address, f"'GET {var}' answered {reply!r}")
        return int(value)

    def _wait(self, what: str, done) -> None:
        deadline = time.monotonic() + self.timeout
        while True:
            fault = self.get("FLT")
            if fault:
                raise HardwareError(self.name, self.address, f"fault FLT {fault} while {what}")
            if done():
                return
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, self.address, f"still {what} after "
                                    f"{self.timeout:g} s")
            time.sleep(POLL_S)

    def _go(self, position: int) -> None:
        position = max(0, min(255, int(round(position))))
        self.set(POS=position, SPE=self.speed, FOR=self.force, GTO=1)
        self._wait("taking the request", lambda: self.get("PRE") == position)
        self._wait("moving", lambda: self.get("OBJ") != 0)

    # --- the Gripper Protocol -------------------------------------------------------------------

    def activate(self) -> None:
        """Activates (a reset first unless already active) and waits for STA 3."""
        if self.get("STA") == 3:
            return
        self.set(ACT=0)
        self._wait("resetting", lambda: self.get("STA") == 0)
        self.set(ACT=1)
        self._wait("activating", lambda: self.get("STA") == 3)

    def open(self, width: float | None = None) -> None:
        self._go(0 if width is None else 255 * (1.0 - min(max(width, 0.0), self.stroke)
                                                / self.stroke))

    def close(self) -> None:
        self._go(255)

    def width(self) -> float:
        return self.stroke * (255 - self.get("POS")) / 255

    def object_detected(self) -> bool:
        return self.get("OBJ") in (1, 2)

    def shutdown(self) -> None:
        self._sock.close()
