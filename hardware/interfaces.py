"""What the runner needs of each device (§6.1; docs/architecture.md §7): Protocols, readings,
errors.

Every pose here is in the world frame of docs/architecture.md §2 (table top z = 0) and describes the
wrist: the flange centre, with the wrist frame of the hand-eye calibration (x forward, z up, so a
top-down gripper has rotation `yaw_matrix(yaw)`). Drivers convert to their own frames (the UR base,
the flange's z-down axes). Every reading carries `stamp`, the host's `time.monotonic()` when the
device measured it (drivers map the device's own clock onto `time.monotonic()`), so that the runner
can refuse stale data.

Drivers import their hardware libraries lazily: this module and the runner import none.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from typing import Protocol, runtime_checkable

import numpy as np

from rfusion_jax.config import WristConfig
from rfusion_jax.types import Intrinsics

# The flange's axes in the wrist frame: the flange z points down along the gripper.
FLANGE_FROM_WRIST = np.diag([1.0, -1.0, -1.0])


class HardwareError(RuntimeError):
    """A device failed; the message names the device and its address."""

    def __init__(self, device: str, address: str, why: str):
        self.device, self.address, self.why = device, address, why
        super().__init__(f"{device} at {address}: {why}")


class DeviceUnreachable(HardwareError):
    """A device did not accept a connection within the connect timeout."""


class DeviceTimeout(HardwareError):
    """A device call did not return within its watchdog period."""


class StaleData(HardwareError):
    """A reading or a state stream is older than `hardware.max_staleness_s`."""


class ProtectiveStop(HardwareError):
    """The arm's controller left normal operation (protective or emergency stop, fault)."""


class SafetyLimit(HardwareError):
    """A command was refused before it was sent (reach box, speed, acceleration, pose)."""


class BadReading(HardwareError):
    """A device returned a reading that cannot be true (not finite, or a negative depth or
    round trip)."""


@dataclasses.dataclass(frozen=True)
class Pose:
    """The wrist in the world: position (3,) m and world-from-wrist rotation (3, 3)."""

    position: np.ndarray
    rotation: np.ndarray
    stamp: float


@dataclasses.dataclass(frozen=True)
class SafetyState:
    """The arm controller's safety mode; `ok` only in normal (or reduced) operation."""

    mode: str
    ok: bool
    stamp: float


@dataclasses.dataclass(frozen=True)
class DepthFrame:
    """A z-depth image (H, W) in metres (0 where invalid) with its pinhole intrinsics."""

    depth: np.ndarray
    intrinsics: Intrinsics
    stamp: float


@dataclasses.dataclass(frozen=True)
class TagReading:
    """One ranging of one EPC (§3 Step 1, §6.1).

    `round_trip` is ‖tag − tx‖ + ‖tag − rx‖ (m) with the system delay removed, meaningful
    only when `valid` (the device produced a range); `snr_db` is the reading's SNR.
    A radio's reading (`hardware.ranging.channel_reading`) keeps what its round trip was
    estimated from: `frequencies` (F,) Hz and `channel` (F,) complex, the measured channel
    ∝ exp(−j 2π f d / c) up to its sign (repeats allowed), `hops` (F,) bool, the entries that
    counted, and `source`, the radio ('llrp', 'bladerf'), so that a replay re-estimates it; a
    device that measures no channel leaves them empty and `source` ''.
    """

    epc: str
    round_trip: float
    snr_db: float
    valid: bool
    stamp: float
    frequencies: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    channel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, complex))
    hops: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))
    source: str = ""


@runtime_checkable
class Arm(Protocol):
    """A 6-DoF arm moving the wrist in straight lines (UR5e, §6.1)."""

    name: str
    address: str

    def tool_pose(self) -> Pose: ...

    def move_linear(self, position: np.ndarray, rotation: np.ndarray, speed: float,
                    acceleration: float) -> None:
        """Moves the wrist in a straight line and returns once it has arrived; raises
        ProtectiveStop, StaleData or DeviceTimeout (after stopping) if it cannot."""

    def stop(self) -> None: ...

    def safety_state(self) -> SafetyState: ...

    def close(self) -> None: ...


@runtime_checkable
class Gripper(Protocol):
    """A parallel-jaw gripper (Robotiq 2F-85)."""

    name: str
    address: str

    def activate(self) -> None: ...

    def open(self, width: float | None = None) -> None:
        """Opens to `width` (m), fully when None, and returns once the fingers stop."""

    def close(self) -> None:
        """Closes until the fingers stop (on an object or fully closed)."""

    def stop(self) -> None:
        """Stops the fingers where they are."""

    def width(self) -> float: ...

    def object_detected(self) -> bool: ...

    def shutdown(self) -> None: ...


@runtime_checkable
class DepthCamera(Protocol):
    """A depth camera on the wrist (RealSense D415)."""

    name: str
    address: str

    def intrinsics(self) -> Intrinsics: ...

    def frame(self) -> DepthFrame: ...

    def close(self) -> None: ...


@runtime_checkable
class Ranger(Protocol):
    """An RFID ranger on the wrist antennas (an LLRP reader, §6.1)."""

    name: str
    address: str
    dwell_s: float  # how long one read listens (s); its watchdog allows for it

    def read(self, epc: str) -> TagReading: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class HandEye:
    """Where the sensors sit relative to the flange: the `wrist` section of the config.

    Offsets are in the wrist frame (x forward, z up; docs/architecture.md §2); the flange frame is
    the wrist frame turned half a turn about x (`FLANGE_FROM_WRIST`). The camera's optical frame is
    assumed aligned with the flange (it looks straight down), as in training.
    """

    camera: tuple[float, float, float]
    tx: tuple[float, float, float]
    rx: tuple[float, float, float]
    antenna_axis: tuple[float, float, float]

    @classmethod
    def from_config(cls, wrist: WristConfig) -> HandEye:
        return cls(wrist.camera_offset, wrist.tx_offset, wrist.rx_offset, wrist.antenna_axis)

    def section(self) -> dict:
        """The config's `wrist` section holding this calibration (YAML-ready, 0.01 mm)."""
        def fmt(v):
            return [round(float(x), 5) for x in v]
        return {"tx_offset": fmt(self.tx), "rx_offset": fmt(self.rx),
                "camera_offset": fmt(self.camera), "antenna_axis": fmt(self.antenna_axis)}


def wrist_yaw(rotation: np.ndarray) -> float:
    """The yaw of a top-down wrist rotation, in (-π, π]."""
    return math.atan2(float(rotation[1, 0]), float(rotation[0, 0]))


def tilt(rotation: np.ndarray) -> float:
    """Angle (rad) between the wrist's z axis and world up: 0 for a top-down gripper."""
    return math.acos(max(-1.0, min(1.0, float(rotation[2, 2]))))


class DeviceClock:
    """Maps a device's own clock (s) onto this host's `time.monotonic()`: the offset is the least
    (arrival − device time) seen so far, since a delay in delivery only adds to it. A reading
    delivered late, or a stream whose clock stops, then shows its true age."""

    def __init__(self):
        self.offset = math.inf

    def observe(self, device_time: float, arrived: float | None = None) -> None:
        """Takes in one reading's device time and when it arrived (default: now)."""
        arrived = time.monotonic() if arrived is None else arrived
        self.offset = min(self.offset, arrived - device_time)

    def host(self, device_time: float) -> float:
        """The host monotonic time of a device time (after at least one `observe`)."""
        return device_time + self.offset


def probe(device: str, host: str, port: int, timeout: float) -> None:
    """Fails fast with DeviceUnreachable naming `device` unless host:port accepts a TCP
    connection within `timeout` seconds (before a library that would block far longer)."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        why = f"no answer within {timeout:g} s" if isinstance(e, TimeoutError) else (
            e.strerror or str(e))
        raise DeviceUnreachable(device, f"{host}:{port}", f"unreachable ({why}); check the "
                                "cable, power and address") from None
