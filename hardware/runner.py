"""The robot loop (§4, §5, §6.1): the jitted search policy and grasp planner on real or simulated
devices, safety first, every device call recorded, and offline replay of a recording.

Search. At each vantage point: range the target's EPC, rotating the gripper in place while the
reading is invalid (§4.3, as `envs.search.range_with_rotation` does in training); capture a depth
frame and resample it to the policy's pinhole; then one jitted call of the functions training
ran: `SearchEnv.update` (carve, fuse, trilaterate), `SearchEnv.is_done` (the stopping rule,
§8.2), `SearchEnv.observation` and the greedy Q-network; move to the chosen point of the action
grid (clipped to the reach box, `SearchEnv.clip_to_reach`).

Grasp (§5). Move so that the camera looks down from `grasp.view_height` above the estimate
(`agents.grasp.grasp_camera_pose`), plan with GG-CNN inside the RF attention mask
(`agents.grasp.plan_grasp`), open to the planned width, descend until the fingertips reach the
grasp centre, close, lift by `retrieval.lift_height` and verify by ranging
(`rfusion_jax.verify.any_hold_verified`, `retrieval.verify_readings` readings) and by the
gripper's object detection.

Safety. Every move is checked before it is sent (`hardware.safety.check_move`: reach box, grasp
floor, speed and acceleration caps, top-down rotation); every device call runs under a watchdog
(`with_watchdog`); readings older than `hardware.max_staleness_s` are refused; on any error or
interrupt the arm is stopped first, then the error is reported naming the device and its
address. With `dry_run` the devices are read and the first moves are printed, and none is sent.

Recording and replay. Every device call (arguments, result or error, and the time its
freshness was judged at), every decision and the outcome go to the session file
(hardware/recording.py). `replay` runs this same loop on a `Replay` backend that answers each
call from the recording, checks that the loop asks for exactly the recorded calls (so the
commands are the same), and compares the decisions.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.search import SearchEnv, Task, antennas, camera_pose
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
    tilt,
    wrist_rotation,
    wrist_yaw,
)
from hardware.recording import MemoryRecorder, Recorder, decode, encode, read_session
from hardware.safety import MAX_TILT, check_fresh, check_move, with_watchdog, wrist_box
from rfusion_jax.config import Config, HardwareConfig
from rfusion_jax.types import GraspPose, Intrinsics, RangeReading, Scene

ROOT = Path(__file__).resolve().parents[1]
DEVICES = ("arm", "gripper", "camera", "ranger")
RECORDED_TYPES = {c.__name__: c for c in (Pose, SafetyState, DepthFrame, TagReading, Intrinsics)}
ERRORS = {c.__name__: c for c in (HardwareError, DeviceUnreachable, DeviceTimeout, StaleData,
                                  ProtectiveStop, SafetyLimit)}
DECISION_KINDS = ("decision", "command", "grasp", "verify", "outcome")


class RunAborted(RuntimeError):
    """The run stopped on an error; the arm was stopped first (the message says how)."""


class ReplayMismatch(RuntimeError):
    """The pipeline asked a replayed device for something other than what was recorded."""


class _DryRunDone(Exception):
    """Raised at the first move of a dry run, after it has been printed."""


def resample_depth(depth: np.ndarray, src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """The z-depth image `dst` would see from the same optical centre and axes as `src`:
    nearest `src` pixel of each `dst` ray, 0 where the ray leaves the `src` image.

    Z-depth is the same in both images (one optical frame), so values are copied, not scaled.
    """
    depth = np.asarray(depth, np.float32)
    if depth.shape != (src.height, src.width):
        raise ValueError(f"depth frame has shape {depth.shape}, its intrinsics say "
                         f"{(src.height, src.width)}")
    v, u = np.mgrid[0:dst.height, 0:dst.width]
    us = np.rint(src.fx * (u - dst.cx) / dst.fx + src.cx).astype(np.int64)
    vs = np.rint(src.fy * (v - dst.cy) / dst.fy + src.cy).astype(np.int64)
    inside = (us >= 0) & (us < src.width) & (vs >= 0) & (vs < src.height)
    out = depth[np.clip(vs, 0, src.height - 1), np.clip(us, 0, src.width - 1)]
    return np.where(inside & np.isfinite(out), out, 0.0).astype(np.float32)


def to_range_reading(cfg: Config, tag: TagReading) -> RangeReading:
    """The device's reading as the pipeline's `RangeReading`, with the training rule for
    validity (`rf.sample_range`: SNR at least `rf.snr_threshold_db`, finite)."""
    ok = bool(tag.valid and math.isfinite(tag.round_trip) and math.isfinite(tag.snr_db)
              and tag.snr_db >= cfg.rf.snr_threshold_db)
    return RangeReading(round_trip=jnp.float32(tag.round_trip if ok else 0.0),
                        snr_db=jnp.float32(tag.snr_db if math.isfinite(tag.snr_db) else 0.0),
                        valid=jnp.asarray(ok))


def _blank_task() -> Task:
    """A placeholder task: on the robot nothing in the pipeline reads the scene or the tag."""
    z = jnp.zeros
    return Task(scene=Scene(geom_type=z(1, jnp.int32), size=z((1, 3)), pos=z((1, 3)),
                            rot=z((1, 3, 3)), active=z(1, bool), table_active=jnp.asarray(True),
                            table_half=z(2)),
                tag=z(3), tag_axis=jnp.array([0.0, 0.0, 1.0]))


class Pipeline:
    """The functions training used, jitted once (`load_pipeline` caches them per config and
    policy file): `decide(state, key, wrist, yaw, depth, reading, fit_plane)` -> (state, obs,
    action) and `target(state, action)` -> the clipped wrist target."""

    def __init__(self, cfg: Config, network, params):
        from agents.dqn import greedy_policy
        self.cfg, self.env = cfg, SearchEnv(cfg)
        env, policy = self.env, greedy_policy(network, params)

        def decide(s, key, wrist, yaw, depth, reading, fit_plane):
            k_plane, k_fuse = jax.random.split(key)
            s = env.update(s, wrist, yaw, depth, reading, k_plane, k_fuse, fit_plane)
            s = s.replace(done=env.is_done(s))
            obs = env.observation(s)
            return s, obs, policy(obs)

        self.decide = jax.jit(decide, static_argnames="fit_plane")
        self.target = jax.jit(lambda s, a: env.clip_to_reach(s.wrist + env.actions[a]))

    def blank(self, wrist: np.ndarray, yaw: float):
        return self.env.blank_state(_blank_task(), jnp.asarray(wrist, jnp.float32),
                                    jnp.asarray(yaw, jnp.float32))

    def warm_up(self) -> None:
        """Compiles everything before any device is touched (no long pause mid-run)."""
        i = self.env.intrinsics
        s = self.blank(np.zeros(3), 0.0)
        depth = jnp.zeros((i.height, i.width))
        reading = RangeReading(jnp.float32(0.0), jnp.float32(0.0), jnp.asarray(False))
        key = jax.random.PRNGKey(0)
        for first in (True, False):
            s1, _, a = self.decide(s, key, s.wrist, s.yaw, depth, reading, fit_plane=first)
        jax.block_until_ready(self.target(s1, a))


@functools.lru_cache(maxsize=4)
def _pipeline(cfg: Config, policy: str, sha256: str) -> Pipeline:
    from agents.dqn import load_policy
    _, network, params, _ = load_policy(policy)
    return Pipeline(cfg, network, params)


def load_pipeline(cfg: Config, policy) -> Pipeline:
    """The pipeline of `cfg` with the policy file `policy`, compiled once per process (replays
    and repeated runs reuse it; the `hardware` section, which it never reads, is left out of
    the key)."""
    return _pipeline(dataclasses.replace(cfg, hardware=HardwareConfig()), str(policy),
                     file_hash(policy))


@functools.lru_cache(maxsize=4)
def load_planner(cfg: Config) -> Callable[..., GraspPose]:
    """GG-CNN (`hardware.ggcnn`) and `agents.grasp.plan_grasp`, jitted once per config:
    `planner(depth, cam_pos, cam_rot, estimate) -> GraspPose`."""
    from agents.ggcnn import load_ggcnn
    from agents.grasp import plan_grasp
    network, params, _ = load_ggcnn(ROOT / cfg.hardware.ggcnn, cfg)
    return jax.jit(lambda depth, cam_pos, cam_rot, estimate: plan_grasp(
        network, params, cfg, depth, cam_pos, cam_rot, estimate))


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


@dataclasses.dataclass(frozen=True)
class Outcome:
    status: str  # retrieved, wrong item, empty grasp, no grasp, grasp out of reach, localized,
    #              dry run
    vantage_points: int
    estimate: list[float]
    travelled: float         # m the wrist moved in straight lines, every move included
    session: str | None


class Runner:
    """One run of the loop (module docstring) on a `Live` or `Replay` backend."""

    def __init__(self, cfg: Config, backend, pipeline: Pipeline, recorder, seed: int = 0,
                 dry_run: bool = False, planner: Callable[..., GraspPose] | None = None,
                 log: Callable[[str], None] = print):
        """`planner(depth, cam_pos, cam_rot, estimate) -> GraspPose`; None: search only."""
        self.cfg, self.backend, self.pipe, self.rec = cfg, backend, pipeline, recorder
        self.key, self.dry_run, self.planner, self.log = jax.random.PRNGKey(seed), dry_run, \
            planner, log
        self.travelled = 0.0
        self.commanded: tuple[np.ndarray, float] | None = None  # the last move's (position, yaw)

    # --- guarded device access ----------------------------------------------------------------

    def _fresh(self, device: str, method: str, *args):
        result, now = self.backend.call(device, method, *args)
        name, address = self.backend.address(device)
        check_fresh(name, address, f"{method} result", result.stamp, now,
                    self.cfg.hardware.max_staleness_s)
        return result

    def pose(self) -> tuple[np.ndarray, float]:
        p = self._fresh("arm", "tool_pose")
        if tilt(p.rotation) > 10 * MAX_TILT:
            raise SafetyLimit(*self.backend.address("arm"), f"the gripper tilts "
                              f"{math.degrees(tilt(p.rotation)):.1f}° from top-down")
        return np.asarray(p.position, np.float64), wrist_yaw(p.rotation)

    def move(self, position, yaw: float, why: str) -> tuple[np.ndarray, float]:
        """Checks, records, sends (unless dry run) a linear move; returns the pose reached,
        which must be within `hardware.arrive_tolerance` and `arrive_yaw_tolerance_deg` of the
        commanded one (kept as `self.commanded`, the anchor of a turn in place)."""
        hw = self.cfg.hardware
        position = np.asarray(position, np.float64)
        rotation = wrist_rotation(yaw)
        check_move(self.cfg, *self.backend.address("arm"), position, rotation, hw.speed,
                   hw.acceleration)
        self.rec.write("command", why=why, position=position, yaw=yaw, speed=hw.speed,
                       acceleration=hw.acceleration, sent=not self.dry_run)
        if self.dry_run:
            self.log(f"  dry run: would move to {_xyz(position)} m, yaw {math.degrees(yaw):.0f}°,"
                     f" {hw.speed:g} m/s, {hw.acceleration:g} m/s² ({why}); checks passed, "
                     f"nothing sent")
            raise _DryRunDone
        start, _ = self.pose()
        self.backend.call("arm", "move_linear", position, rotation, hw.speed, hw.acceleration)
        self.commanded = (position, yaw)
        reached, reached_yaw = self.pose()
        miss, turn = float(np.linalg.norm(reached - position)), abs(_wrap(reached_yaw - yaw))
        if miss > hw.arrive_tolerance or turn > math.radians(hw.arrive_yaw_tolerance_deg):
            raise HardwareError(*self.backend.address("arm"), f"stopped {100 * miss:.1f} cm and "
                                f"{math.degrees(turn):.1f}° from the target of '{why}' "
                                f"(hardware.arrive_tolerance = {hw.arrive_tolerance:g} m, "
                                f"arrive_yaw_tolerance_deg = {hw.arrive_yaw_tolerance_deg:g})")
        self.travelled += float(np.linalg.norm(reached - start))
        return reached, reached_yaw

    def read_range(self, wrist: np.ndarray, yaw: float):
        """A reading at the wrist pose (`wrist`, `yaw`) reached, turning the gripper by
        `env.rotation_step_deg` in place about the commanded pose (`self.commanded`) while it
        is invalid (§4.3; `envs.search.range_with_rotation`). Returns (reading, wrist, yaw) of
        the kept try."""
        env = self.cfg.env
        anchor, yaw0 = self.commanded
        for r in range(env.max_rotations + 1):
            if r:
                wrist, yaw = self.move(anchor, _wrap(yaw0 + math.radians(env.rotation_step_deg)
                                                     * r), f"rotate the gripper "
                                       f"{env.rotation_step_deg:g}° in place (§4.3)")
            reading = to_range_reading(self.cfg, self._fresh("ranger", "read",
                                                             self.cfg.hardware.epc))
            if bool(reading.valid):
                break
        return reading, wrist, yaw

    def read_depth(self, intrinsics: Intrinsics) -> np.ndarray:
        frame = self._fresh("camera", "frame")
        return resample_depth(frame.depth, frame.intrinsics, intrinsics)

    # --- the stages -----------------------------------------------------------------------------

    def search(self):
        """Vantage points until the stopping rule or the slots end; returns the final state."""
        cfg, pipe = self.cfg, self.pipe
        wrist, yaw = self.pose()
        lo, hi = np.array(cfg.workspace.reach_lower), np.array(cfg.workspace.reach_upper)
        tol = cfg.hardware.arrive_tolerance
        if np.any(wrist < lo - tol) or np.any(wrist > hi + tol):
            raise SafetyLimit(*self.backend.address("arm"), f"the start pose {_xyz(wrist)} m is "
                              f"outside the reach box {_xyz(lo)}-{_xyz(hi)}; jog the arm into it")
        self.commanded = (np.clip(wrist, lo, hi), yaw)
        s = pipe.blank(wrist, yaw)
        for t in range(cfg.env.max_vantage_points):
            reading, wrist, yaw = self.read_range(wrist, yaw)
            depth = self.read_depth(pipe.env.intrinsics)
            s, obs, action = pipe.decide(s, jax.random.fold_in(self.key, t),
                                         jnp.asarray(wrist, jnp.float32),
                                         jnp.asarray(yaw, jnp.float32), jnp.asarray(depth),
                                         reading, fit_plane=t == 0)
            self.rec.write("decision", vantage_point=t + 1, wrist=np.asarray(s.wrist),
                           yaw=np.asarray(s.yaw), round_trip=np.asarray(reading.round_trip),
                           valid=np.asarray(reading.valid), estimate=np.asarray(s.estimate),
                           estimate_ok=np.asarray(s.estimate_ok), done=np.asarray(s.done),
                           obs=np.asarray(obs), action=np.asarray(action))
            rt = f"{float(reading.round_trip):.3f} m" if bool(reading.valid) else "no read"
            est = _xyz(np.asarray(s.estimate)) if bool(s.estimate_ok) else "none yet"
            self.log(f"  vp {t + 1:2d}  wrist {_xyz(wrist)}  round trip {rt:>9}  estimate "
                     f"{est}{'  (stop)' if bool(s.done) else ''}")
            if bool(s.done):
                break
            wrist, yaw = self.move(np.asarray(pipe.target(s, action)), yaw,
                                   f"vantage point {t + 2} (action {int(action)})")
        return s

    def grasp(self, estimate: np.ndarray) -> str:
        """View, plan, grasp and verify once above `estimate` (§5); returns the status."""
        from agents.grasp import grasp_camera_pose, grasp_intrinsics
        from rfusion_jax.verify import any_hold_verified
        cfg, r = self.cfg, self.cfg.retrieval
        view_pos, view_rot = grasp_camera_pose(cfg, jnp.asarray(estimate, jnp.float32))
        view_yaw = wrist_yaw(np.asarray(view_rot) @ np.diag([1.0, -1.0, -1.0]))
        view_wrist = np.clip(np.asarray(view_pos) - wrist_rotation(view_yaw) @ np.asarray(
            cfg.wrist.camera_offset), *wrist_box(cfg))  # near the box's faces: as close as it may
        wrist, yaw = self.move(view_wrist, view_yaw, "pre-grasp view above the estimate (§5)")
        cam_pos, cam_rot = camera_pose(cfg, jnp.asarray(wrist, jnp.float32),
                                       jnp.asarray(yaw, jnp.float32))
        depth = self.read_depth(grasp_intrinsics(cfg))
        g = jax.tree.map(np.asarray, self.planner(jnp.asarray(depth), cam_pos, cam_rot,
                                                  jnp.asarray(estimate, jnp.float32)))
        self.rec.write("grasp", centre=g.centre, yaw=g.yaw, width=g.width, quality=g.quality,
                       valid=g.valid)
        self.log(f"  grasp at {_xyz(g.centre)} m, yaw {math.degrees(float(g.yaw)):.0f}°, width "
                 f"{100 * float(g.width):.1f} cm, quality {float(g.quality):.2f}")
        if not bool(g.valid):
            return "no grasp"
        g_yaw = _wrap(float(g.yaw), math.pi)  # yaw and yaw + π are the same grasp
        at = np.asarray(g.centre, np.float64) - wrist_rotation(g_yaw) @ np.asarray(
            r.fingertip_offset)
        above = at + np.array([0.0, 0.0, r.lift_height])
        above[2] = min(above[2], cfg.workspace.reach_upper[2])
        lo, hi = wrist_box(cfg)
        if np.any(at < lo) or np.any(at > hi):  # e.g. a pixel past the table's edge
            self.log(f"  the grasp needs the wrist at {_xyz(at)} m, outside the reach box")
            return "grasp out of reach"
        self.backend.call("gripper", "open", float(g.width))
        self.move(above, g_yaw, "above the grasp")
        self.move(at, g_yaw, "descend to the grasp (§5)")
        self.backend.call("gripper", "close")
        wrist, yaw = self.move(above, g_yaw, "lift")
        detected, _ = self.backend.call("gripper", "object_detected")
        readings = [to_range_reading(cfg, self._fresh("ranger", "read", cfg.hardware.epc))
                    for _ in range(r.verify_readings)]
        readings = jax.tree.map(lambda *x: jnp.stack(x), *readings)
        tx, rx, _ = antennas(cfg, jnp.asarray(wrist, jnp.float32), jnp.asarray(yaw, jnp.float32))
        fingertip = wrist + wrist_rotation(yaw) @ np.asarray(r.fingertip_offset)
        _, verified = any_hold_verified(readings, jnp.asarray(fingertip, jnp.float32), tx, rx,
                                        r.verify_tolerance)
        verified = bool(verified)
        self.rec.write("verify", detected=bool(detected), verified=verified,
                       round_trip=np.asarray(readings.round_trip),
                       valid=np.asarray(readings.valid))
        if not detected:
            return "empty grasp"
        return "retrieved" if verified else "wrong item"

    def run(self, session: str | None = None) -> Outcome:
        """Search, then grasp; stops the arm on any error (RunAborted says what happened)."""
        s = None
        try:
            state, _ = self.backend.call("arm", "safety_state")
            if not state.ok:
                raise ProtectiveStop(*self.backend.address("arm"), f"safety mode {state.mode} "
                                     "before the start; clear it on the teach pendant")
            if not self.dry_run:
                self.backend.call("gripper", "activate")
                self.backend.call("gripper", "open", None)
            s = self.search()
            est = np.asarray(s.estimate, np.float64)
            status = "localized"
            if self.planner is not None:
                status = self.grasp(est)
        except _DryRunDone:
            status = "dry run"
        except BaseException as e:
            note = self.safe_stop()
            self.rec.write("error", type=type(e).__name__, message=str(e), stop=note)
            raise RunAborted(f"{e}; {note}") from e
        vps = int(s.t) if s is not None else 0
        estimate = [float(x) for x in np.asarray(s.estimate)] if s is not None else []
        self.rec.write("outcome", status=status, vantage_points=vps, estimate=estimate,
                       travelled=self.travelled)
        return Outcome(status, vps, estimate, self.travelled, session)

    def safe_stop(self) -> str:
        """Stops the arm, then the gripper (nothing to stop in a dry run); says whether that
        worked."""
        if self.dry_run:
            return "dry run: nothing was sent"
        try:
            self.backend.call("arm", "stop")
            note = "the arm was stopped"
        except Exception as e:  # the stop itself failed: the operator must act
            note = f"stopping the arm FAILED too ({e}); use the emergency stop"
        try:
            self.backend.call("gripper", "stop")
        except Exception as e:
            note += f"; stopping the gripper failed too ({e})"
        return note


def _wrap(angle: float, period: float = 2 * math.pi) -> float:
    """`angle` in [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


def _xyz(v) -> str:
    return "(" + ", ".join(f"{float(x):+.3f}" for x in v) + ")"


# --- devices, sessions, the two commands ---------------------------------------------------------

def check_robot(cfg: Config, robot: str) -> None:
    """Refuses, before anything connects or compiles, a config that `robot` cannot run."""
    if robot not in ("sim", "ur5e"):
        raise ValueError(f"--robot must be 'sim' or 'ur5e', got {robot!r}")
    if robot == "ur5e" and cfg.hardware.ranger == "bladerf":
        raise ValueError("hardware.ranger = bladerf: the BladeRF ranger is experimental and "
                         "refused until a test on recorded samples shows a sane round trip "
                         "(hardware/bladerf_ranger.py lists what it lacks); use "
                         "hardware.ranger=llrp")
    if robot == "ur5e" and not cfg.hardware.epc:
        raise ValueError("hardware.epc is empty: give the target tag's EPC, e.g. --set "
                         "hardware.epc=E2801160600002084A3F1A2B")


def make_devices(cfg: Config, robot: str, seed: int) -> dict[str, Any]:
    """The four devices of `robot` ('sim' or 'ur5e'), connected; unreachable ones fail within
    `hardware.connect_timeout_s` naming themselves and their address."""
    check_robot(cfg, robot)
    if robot == "sim":
        from hardware.sim import SimArm, SimCamera, SimGripper, SimRanger, SimWorld
        world = SimWorld(cfg, jax.random.fold_in(jax.random.PRNGKey(seed), 1))
        return {"arm": SimArm(world), "gripper": SimGripper(world), "camera": SimCamera(world),
                "ranger": SimRanger(world)}
    from hardware.llrp_ranger import LLRPRanger
    from hardware.realsense import RealSenseCamera
    from hardware.robotiq import RobotiqGripper
    from hardware.ur5e import UR5eArm
    devices: dict[str, Any] = {}
    try:
        for name, cls in (("arm", UR5eArm), ("gripper", RobotiqGripper),
                          ("camera", RealSenseCamera), ("ranger", LLRPRanger)):
            devices[name] = cls(cfg)
    except BaseException:
        close_devices(devices)
        raise
    return devices


def close_devices(devices: dict[str, Any]) -> None:
    for name in ("arm", "gripper", "camera", "ranger"):
        dev = devices.get(name)
        if dev is not None:
            try:
                (dev.shutdown if name == "gripper" else dev.close)()
            except Exception:  # closing is best effort; the arm was stopped before
                pass


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def robot_config(policy_cfg: Config, robot_cfg: Config, overrides=()) -> Config:
    """The policy's config (what it was trained with) with the robot's own sections
    (`workspace`, `wrist`, `grasp`, `retrieval`, `hardware`) from the robot's config, then
    `overrides`."""
    from rfusion_jax.config import with_sections
    return with_sections(policy_cfg, robot_cfg,
                         ("workspace", "wrist", "grasp", "retrieval", "hardware"), overrides)


def policy_config(policy_path) -> Config:
    """The config a policy was trained with, from its header alone: building its network
    (`agents.dqn.load_policy`, seconds) waits until the devices answer. A header whose config
    does not parse is left to `load_policy`, which names the field."""
    from agents.checkpoint import read_header
    from agents.dqn import load_policy
    from rfusion_jax.config import ConfigError, config_from_dict
    header, _ = read_header(policy_path)
    try:
        return config_from_dict(header["config"])
    except (KeyError, ConfigError):
        return load_policy(policy_path)[0]


def run_robot(robot: str, config_path, overrides, policy_path, seed: int, out_dir,
              dry_run: bool = False, grasp: bool = True, planner=None,
              log: Callable[[str], None] = print) -> Outcome:
    """`rfusion run`: check the config, connect every device, then compile and run the loop
    once, recording it; returns the outcome. A bad config or an unreachable device fails
    before the (tens of seconds of) compiling."""
    from rfusion_jax.config import load_config, to_dict
    cfg = robot_config(policy_config(policy_path), load_config(config_path), overrides)
    check_robot(cfg, robot)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path(out_dir) / f"session-{stamp}-{robot}-seed{seed}.jsonl"
    n = 1
    while path.exists():
        n += 1
        path = Path(out_dir) / f"session-{stamp}-{robot}-seed{seed}-{n}.jsonl"
    recorder = Recorder(path, {"config": to_dict(cfg), "policy": str(policy_path),
                               "policy_sha256": file_hash(policy_path), "seed": seed,
                               "robot": robot, "dry_run": dry_run, "grasp": grasp,
                               "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    devices: dict[str, Any] = {}
    try:
        log(f"connecting to the {robot} devices ...")
        devices = make_devices(cfg, robot, seed)
        if grasp and planner is None:
            planner = load_planner(cfg)
        pipeline = load_pipeline(cfg, policy_path)
        if not dry_run:  # a dry run sends no move, so a pause to compile harms nothing
            log("compiling the pipeline ...")
            pipeline.warm_up()
    except BaseException as e:
        recorder.write("error", type=type(e).__name__, message=str(e), stop="nothing was moving")
        close_devices(devices)
        recorder.close()
        raise
    try:
        runner = Runner(cfg, Live(cfg, devices, recorder), pipeline, recorder, seed, dry_run,
                        planner if grasp else None, log)
        return runner.run(str(path))
    finally:
        close_devices(devices)
        recorder.close()


def replay_session(path, planner=None, log: Callable[[str], None] = print) -> dict:
    """`rfusion replay`: re-runs the recorded session offline through the same loop and
    compares every decision (actions, estimates, grasp, outcome) with the recorded ones."""
    from rfusion_jax.config import config_from_dict
    header, events = read_session(path)
    cfg = config_from_dict(header["config"])
    policy = Path(header["policy"])
    if not policy.exists() or file_hash(policy) != header["policy_sha256"]:
        raise ReplayMismatch(f"{path}: the recorded policy {policy} is missing or has changed "
                             "(sha256 differs)")
    if header["grasp"] and planner is None and any(e["kind"] == "grasp" for e in events):
        planner = load_planner(cfg)
    recorder = MemoryRecorder()
    runner = Runner(cfg, Replay(events), load_pipeline(cfg, policy), recorder, header["seed"],
                    header["dry_run"], planner if header["grasp"] else None, log)
    try:
        runner.run()
    except RunAborted as e:
        if isinstance(e.__cause__, ReplayMismatch):
            raise e.__cause__ from None
    recorded = [e for e in events if e["kind"] in DECISION_KINDS]
    replayed = [e for e in recorder.events if e["kind"] in DECISION_KINDS]
    strip = lambda e: {k: v for k, v in e.items() if k != "wall"}
    first = next((i for i, (a, b) in enumerate(zip(recorded, replayed)) if strip(a) != strip(b)),
                 None)
    if first is None and len(recorded) != len(replayed):
        first = min(len(recorded), len(replayed))
    return {"session": str(path), "decisions": len(recorded), "identical": first is None,
            "first_difference": first, "recorded": recorded, "replayed": replayed}
