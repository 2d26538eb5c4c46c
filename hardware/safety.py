"""Safety first (docs/architecture.md §7): every command is checked before it is sent, every device
call runs under a watchdog, and only fresh data that can be true is acted on.

The wrist may go anywhere in the reach box and, to grasp, down to where the fingertips stay
`hardware.min_fingertip_z` above the table; speeds and accelerations are capped; the gripper
must look straight down. The runner stops the arm on any failure these raise.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from hardware.interfaces import (
    BadReading,
    DepthFrame,
    DeviceTimeout,
    Pose,
    SafetyLimit,
    StaleData,
    TagReading,
    tilt,
)
from rfusion_jax.config import Config

MAX_TILT = 1e-3  # rad: a commanded rotation must be top-down to within this


def wrist_box(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of where the wrist may be sent: the reach box in x and y; in z
    from the grasp floor (fingertips `min_fingertip_z` above the table) to its top."""
    lower = np.array(cfg.workspace.reach_lower, float)
    upper = np.array(cfg.workspace.reach_upper, float)
    lower[2] = cfg.hardware.min_fingertip_z - cfg.retrieval.fingertip_offset[2]
    return lower, upper


def check_move(cfg: Config, device: str, address: str, position: np.ndarray,
               rotation: np.ndarray, speed: float, acceleration: float) -> None:
    """Raises SafetyLimit naming what is wrong unless the move may be sent."""
    hw = cfg.hardware
    if not 0.0 < speed <= hw.max_speed:
        raise SafetyLimit(device, address, f"speed {speed:g} m/s outside (0, {hw.max_speed:g}]"
                          " (hardware.max_speed)")
    if not 0.0 < acceleration <= hw.max_acceleration:
        raise SafetyLimit(device, address, f"acceleration {acceleration:g} m/s² outside (0, "
                          f"{hw.max_acceleration:g}] (hardware.max_acceleration)")
    position, rotation = np.asarray(position, float), np.asarray(rotation, float)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise SafetyLimit(device, address, f"target position {position.tolist()} is not a "
                          "finite 3-vector")
    lower, upper = wrist_box(cfg)
    for axis, v, lo, hi in zip("xyz", position, lower, upper):
        if not lo - 1e-9 <= v <= hi + 1e-9:
            raise SafetyLimit(device, address, f"target {axis} = {v:.3f} m outside [{lo:.3f}, "
                              f"{hi:.3f}] (reach box and hardware.min_fingertip_z)")
    if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
        raise SafetyLimit(device, address, "target rotation is not a rotation matrix")
    if tilt(rotation) > MAX_TILT:
        raise SafetyLimit(device, address, f"target rotation tilts {np.degrees(tilt(rotation)):.2f}"
                          "° from top-down")


def check_fresh(device: str, address: str, what: str, stamp: float, now: float,
                limit: float) -> None:
    """Raises StaleData unless a reading stamped `stamp` is at most `limit` s old at `now`."""
    age = now - stamp
    if not age <= limit:
        raise StaleData(device, address, f"{what} is {age:.2f} s old (limit "
                        f"hardware.max_staleness_s = {limit:g} s)")


def reading_problem(reading: Any) -> str:
    """'' when `reading` can be true, else what is wrong with it: a pose must be finite, a depth
    image finite and nowhere negative (0 is no depth), a valid tag reading must have a finite
    SNR and a finite, positive round trip (an invalid one carries no range)."""
    if isinstance(reading, Pose):
        if not (np.all(np.isfinite(reading.position)) and np.all(np.isfinite(reading.rotation))):
            return f"the pose {np.asarray(reading.position).tolist()} is not finite"
    elif isinstance(reading, DepthFrame):
        depth = np.asarray(reading.depth)
        bad = int(np.count_nonzero(~(np.isfinite(depth) & (depth >= 0.0))))
        if bad:
            return f"{bad} of {depth.size} depth pixels are NaN, infinite or negative"
    elif isinstance(reading, TagReading) and reading.valid:
        if not (math.isfinite(reading.round_trip) and reading.round_trip > 0.0
                and math.isfinite(reading.snr_db)):
            return (f"a valid reading with round trip {reading.round_trip:g} m and SNR "
                    f"{reading.snr_db:g} dB")
    return ""


def check_reading(device: str, address: str, what: str, reading: Any) -> None:
    """Raises BadReading naming the device unless `reading` can be true (`reading_problem`)."""
    why = reading_problem(reading)
    if why:
        raise BadReading(device, address, f"{what}: {why}")


def with_watchdog(device: str, address: str, what: str, timeout: float, fn: Callable[..., Any],
                  *args: Any) -> Any:
    """`fn(*args)`, or DeviceTimeout naming the device and `what` was asked of it if it has not
    returned in `timeout` s.

    The call runs on a daemon thread, so a device that hangs for ever cannot hang the runner
    (or its exit); its exception, if any, is re-raised here.
    """
    out: dict[str, Any] = {}

    def target():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # handed to the caller's thread
            out["error"] = e

    thread = threading.Thread(target=target, daemon=True, name=f"watchdog-{device}")
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        raise DeviceTimeout(device, address, f"{what} gave no answer within {timeout:g} s")
    if "error" in out:
        raise out["error"]
    return out["value"]
