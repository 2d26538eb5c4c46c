"""The two backends the runner calls devices through: `Live` calls the devices under their
watchdogs and records every call (arguments, result or error, and the time its freshness is
judged at); `Replay` answers the same calls from a recording, in order, checking that each
request is the recorded one (so a replay sends exactly the recorded commands)."""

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


class Live:
    """Calls the devices, each under its watchdog, and records every call."""

    def __init__(self, cfg: Config, devices: dict[str, Any], recorder,
                 clock: Callable[[], float] = time.monotonic):
        self.cfg, self.devices, self.recorder, self.clock = cfg, devices, recorder, clock

    def address(self, device: str) -> tuple[str, str]:
        d = self.devices[device]
        return d.name, d.address

    def call(self, device: str, method: str, *args) -> tuple[Any, float]:
        dev, hw = self.devices[device], self.cfg.hardware
        timeout = hw.call_timeout_s + (hw.move_timeout_s if method == "move_linear" else
                                       dev.dwell_s if method == "read" else 0.0)
        try:
            result = with_watchdog(dev.name, dev.address, method, timeout, getattr(dev, method),
                                   *args)
        except Exception as e:
            err = e if isinstance(e, HardwareError) else HardwareError(
                dev.name, dev.address, f"{method} failed: {type(e).__name__}: {e}")
            self.recorder.write("call", device=device, method=method, args=list(args),
                                error={"type": type(err).__name__, "device": err.device,
                                       "address": err.address, "why": err.why})
            raise err from e
        now = self.clock()
        self.recorder.write("call", device=device, method=method, args=list(args),
                            result=result, now=now, name=dev.name, address=dev.address)
        return result, now


class Replay:
    """Answers the loop's device calls from a recording, in order, checking each request."""

    def __init__(self, events: list[dict]):
        self.calls = [e for e in events if e["kind"] == "call"]
        self.index = 0
        self.names = {e["device"]: (e["name"], e["address"]) for e in self.calls if "name" in e}

    def address(self, device: str) -> tuple[str, str]:
        return self.names.get(device, (device, "replay"))

    def call(self, device: str, method: str, *args) -> tuple[Any, float]:
        if self.index >= len(self.calls):
            raise ReplayMismatch(f"the recording ends after {self.index} calls, the pipeline "
                                 f"asked for {device}.{method} next")
        e = self.calls[self.index]
        asked = json.loads(json.dumps(encode(list(args))))
        if (e["device"], e["method"]) != (device, method) or e["args"] != asked:
            raise ReplayMismatch(f"call {self.index + 1}: recorded {e['device']}.{e['method']}"
                                 f"{_brief(e['args'])}, the pipeline asked for {device}."
                                 f"{method}{_brief(asked)}")
        self.index += 1
        if "error" in e:
            err = e["error"]
            raise ERRORS.get(err["type"], HardwareError)(err["device"], err["address"], err["why"])
        return decode(e["result"], RECORDED_TYPES), e["now"]


def _brief(args: Any) -> str:
    text = json.dumps(args)
    return f"({text[:120]}{'...' if len(text) > 120 else ''})"

