"""The two backends the runner calls devices through: `Live` calls the devices under their
watchdogs and records every call (arguments, result or error, and the time its freshness is
judged at); `Replay` answers the same calls from a recording, in order, checking that each
request is the recorded one (so a replay sends exactly the recorded commands).

A session that stopped on an error ends with the runner's stop calls (`stop` is called only
then: the arm's, then the gripper's) and an `error` event. Where the error came from outside the
devices (the pipeline, a Ctrl-C between calls) the replay, which does not fail there, asks for
another call than the stop: `Replay` then raises `RecordingEnds`, and the replay ends where the
session did."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from hardware.interfaces import (
    DepthFrame,
    DeviceTimeout,
    DeviceUnreachable,
    HardwareError,
    Pose,
    ProtectiveStop,
    SafetyLimit,
    SafetyState,
    StaleData,
    TagReading,
)
from hardware.recording import decode, encode
from hardware.safety import with_watchdog
from rfusion_jax.config import Config
from rfusion_jax.types import Intrinsics

RECORDED_TYPES = {c.__name__: c for c in (Pose, SafetyState, DepthFrame, TagReading, Intrinsics)}
ERRORS = {c.__name__: c for c in (HardwareError, DeviceUnreachable, DeviceTimeout, StaleData,
                                  ProtectiveStop, SafetyLimit)}


class ReplayMismatch(RuntimeError):
    """The pipeline asked a replayed device for something other than what was recorded."""


class RecordingEnds(Exception):
    """A replay reached the point where the recorded session stopped on an error."""


class Live:
    """Calls the devices, each under its watchdog, and records every call."""

    def __init__(self, cfg: Config, devices: dict[str, Any], recorder,
                 clock: Callable[[], float] = time.monotonic):
        self.cfg, self.devices, self.recorder, self.clock = cfg, devices, recorder, clock

    def address(self, device: str) -> tuple[str, str]:
        d = self.devices[device]
        return d.name, d.address

    def call(self, device: str, method: str, *args) -> tuple[Any, float]:
        """`device.method(*args)` under its watchdog: (result, when it arrived). A failure is
        recorded and raised as a HardwareError naming the device; a Ctrl-C during the call is
        recorded and raised again, saying which call it interrupted."""
        dev, hw = self.devices[device], self.cfg.hardware
        timeout = hw.call_timeout_s + (hw.move_timeout_s if method == "move_linear" else
                                       dev.dwell_s if method == "read" else 0.0)
        try:
            result = with_watchdog(dev.name, dev.address, method, timeout, getattr(dev, method),
                                   *args)
        except KeyboardInterrupt as e:
            self._failed(device, method, args, "KeyboardInterrupt", dev.name, dev.address,
                         method)
            raise interrupted(dev.name, dev.address, method) from e
        except Exception as e:
            err = e if isinstance(e, HardwareError) else HardwareError(
                dev.name, dev.address, f"{method} failed: {type(e).__name__}: {e}")
            self._failed(device, method, args, type(err).__name__, err.device, err.address,
                         err.why)
            raise err from e
        now = self.clock()
        self.recorder.write("call", device=device, method=method, args=list(args),
                            result=result, now=now, name=dev.name, address=dev.address)
        return result, now

    def _failed(self, device: str, method: str, args: tuple, kind: str, name: str,
                address: str, why: str) -> None:
        self.recorder.write("call", device=device, method=method, args=list(args),
                            error={"type": kind, "device": name, "address": address, "why": why})


class Replay:
    """Answers the loop's device calls from a recording, in order, checking each request."""

    def __init__(self, events: list[dict]):
        self.calls = [e for e in events if e["kind"] == "call"]
        self.index = 0
        self.names = {e["device"]: (e["name"], e["address"]) for e in self.calls if "name" in e}
        errors = [str(e.get("message")) for e in events if e["kind"] == "error"]
        self.stopped = errors[-1] if errors else None  # what stopped the recorded session
        self.stop_at = next((i for i, e in enumerate(self.calls) if e["method"] == "stop"),
                            len(self.calls))  # where its stop calls begin

    def address(self, device: str) -> tuple[str, str]:
        return self.names.get(device, (device, "replay"))

    def call(self, device: str, method: str, *args) -> tuple[Any, float]:
        """The recorded answer to the next call, which must be `device.method(*args)`."""
        asked = json.loads(json.dumps(encode(list(args))))
        e = self.calls[self.index] if self.index < len(self.calls) else None
        same = e is not None and (e["device"], e["method"], e["args"]) == (device, method, asked)
        if not same and self.stopped is not None and self.index == self.stop_at:
            raise RecordingEnds(f"the recorded session stopped here: {self.stopped}")
        if e is None:
            raise ReplayMismatch(f"the recording ends after {self.index} calls, the pipeline "
                                 f"asked for {device}.{method} next")
        if not same:
            raise ReplayMismatch(f"call {self.index + 1}: recorded {e['device']}.{e['method']}"
                                 f"{_brief(e['args'])}, the pipeline asked for {device}."
                                 f"{method}{_brief(asked)}")
        self.index += 1
        if "error" in e:
            raise recorded_error(e["error"])
        return decode(e["result"], RECORDED_TYPES), e["now"]


def recorded_error(err: dict) -> BaseException:
    """The exception a recorded call raised: its HardwareError, or the Ctrl-C that stopped it."""
    if err["type"] == "KeyboardInterrupt":
        return interrupted(err["device"], err["address"], err["why"])
    return ERRORS.get(err["type"], HardwareError)(err["device"], err["address"], err["why"])


def interrupted(name: str, address: str, method: str) -> KeyboardInterrupt:
    """The Ctrl-C that stopped a call, saying which (`name` at `address`: `method`)."""
    return KeyboardInterrupt(f"during {name} at {address}: {method}")


def _brief(args: Any) -> str:
    text = json.dumps(args)
    return f"({text[:120]}{'...' if len(text) > 120 else ''})"
