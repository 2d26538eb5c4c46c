"""The robot loop (§4, §5, §6.1): the jitted search policy and grasp planner on real or simulated
devices, safety first, every device call recorded, and offline replay of a recording.

Search. At each vantage point: range the target's EPC, rotating the gripper in place while the
reading is invalid (§4.3, as `envs.search.range_with_rotation` does in training); capture a depth
frame and resample it to the policy's pinhole; then one jitted call of the functions training
ran: `SearchEnv.update` (carve, fuse, trilaterate), `SearchEnv.is_done` (the stopping rule,
§8.2), `SearchEnv.observation` and the greedy Q-network; move to the chosen point of the action
grid (clipped to the reach box, `SearchEnv.clip_to_reach`).

Retrieval (§5, `Runner.retrieve`, the robot's `envs.retrieval.run_retrieval`). Move so that the
camera looks down from `grasp.view_height` above the estimate
(`agents.grasping.planner.grasp_camera_pose`), plan with GG-CNN inside the RF attention mask away
from the grasps that just lifted nothing (the simulated loop's planner,
`agents.evaluation.retrieval.grasp_planner`), open to the planned width, descend until the
fingertips reach the grasp centre, close and lift by `retrieval.lift_height`. A lifted item is
verified by ranging (`rfusion_jax.verify.any_hold_verified` over `retrieval.verify_readings`
readings; when none reads, from beside the pile with `rfusion_jax.verify.hold_decided`): the target
ends the loop, a wrong item is put down at `hardware.set_aside_position`. Before each retry the tag
is re-ranged from above the estimate (`rfusion_jax.verify.target_moved`) and, if it moved, localized
again with the search above. `retrieval.max_empty_grasps` consecutive empty grasps abort;
`retrieval.max_picks` grasps give up.

Safety. Every move is checked before it is sent (`hardware.safety.check_move`: reach box, grasp
floor, speed and acceleration caps, top-down rotation), and the pose reached must lie within
`hardware.arrive_tolerance` and `arrive_yaw_tolerance_deg` of the commanded one (a turn in place
turns about the commanded pose, not the reached one, which a real arm leaves by micrometres);
every device call runs under a watchdog (`with_watchdog`; a ranger's read adds its dwell);
readings older than `hardware.max_staleness_s` by the device's own clock are refused, and so
are readings that cannot be true (`hardware.safety.check_reading`: a pose that is not finite,
NaN or negative depth, a valid tag reading without a finite positive round trip); on any error
or interrupt the arm is stopped first, then the gripper, then the error is reported on one
line (`fault_text`) naming the device and its address. With `dry_run` the devices are read and
the first moves are printed, and none is sent.

Recording and replay. Every device call goes through a backend (hardware/backends.py): `Live`
records each call, every decision and the outcome go to the session file (hardware/recording.py);
on a `Replay` backend this same loop is answered from a recording (hardware/session.py
`replay_session` compares the decisions).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.search import antennas, camera_pose, fingertips, yaw_matrix
from hardware.interfaces import HardwareError, ProtectiveStop, SafetyLimit, tilt, wrist_yaw
from hardware.pipeline import Pipeline, resample_depth, to_range_reading
from hardware.safety import MAX_TILT, check_fresh, check_move, check_reading, wrist_box
from rfusion_jax.config import Config
from rfusion_jax.files import one_line
from rfusion_jax.types import GraspPose, Intrinsics, RangeReading


class RunAborted(RuntimeError):
    """The run stopped on an error; the arm was stopped first (the message says how)."""


class _DryRunDone(Exception):
    """Raised at the first move of a dry run, after it has been printed."""


@dataclasses.dataclass(frozen=True)
class Outcome:
    status: str  # retrieved, aborted after N empty grasps, gave up after N grasps, localized,
    #              dry run
    picks: int               # grasps that lifted an item
    vantage_points: int      # of the first localization round
    estimate: list[float]    # the last localization round's
    travelled: float         # m the wrist moved in straight lines, every move included
    session: str | None


class Runner:
    """One run of the loop (module docstring) on a `Live` or `Replay` backend."""

    def __init__(self, cfg: Config, backend, pipeline: Pipeline, recorder, seed: int = 0,
                 dry_run: bool = False, planner: Callable[..., GraspPose] | None = None,
                 log: Callable[[str], None] = print):
        """`planner(depth, cam_pos, cam_rot, estimate, avoid) -> GraspPose` (`load_planner`);
        None: search only."""
        self.cfg, self.backend, self.pipe, self.rec = cfg, backend, pipeline, recorder
        self.key, self.dry_run, self.planner, self.log = jax.random.PRNGKey(seed), dry_run, \
            planner, log
        self.travelled = 0.0
        self.commanded: tuple[np.ndarray, float] | None = None  # the last move's (position, yaw)
        self.rounds = 0  # localization rounds so far

    # --- guarded device access ----------------------------------------------------------------

    def _fresh(self, device: str, method: str, *args):
        """The reading `device.method(*args)`, refused unless it is fresh and can be true."""
        result, now = self.backend.call(device, method, *args)
        name, address = self.backend.address(device)
        check_fresh(name, address, f"{method} result", result.stamp, now,
                    self.cfg.hardware.max_staleness_s)
        check_reading(name, address, f"{method} result", result)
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
        rotation = np.asarray(yaw_matrix(yaw), np.float64)
        check_move(self.cfg, *self.backend.address("arm"), position, rotation, hw.speed,
                   hw.acceleration)
        self.rec.write("command", why=why, position=position, yaw=yaw, speed=hw.speed,
                       acceleration=hw.acceleration, sent=not self.dry_run)
        if self.dry_run:
            self.log(f"  dry run: would move to {xyz_text(position)} m, yaw "
                     f"{math.degrees(yaw):.0f}°, {hw.speed:g} m/s, {hw.acceleration:g} m/s² "
                     f"({why}); checks passed, nothing sent")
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
            raise SafetyLimit(*self.backend.address("arm"), f"the start pose {xyz_text(wrist)} m "
                              f"is outside the reach box {xyz_text(lo)}-{xyz_text(hi)}; jog the "
                              "arm into it")
        self.commanded = (np.clip(wrist, lo, hi), yaw)
        key = jax.random.fold_in(self.key, self.rounds)  # each localization round its own
        self.rounds += 1
        s = pipe.blank(wrist, yaw)
        for t in range(cfg.env.max_vantage_points):
            reading, wrist, yaw = self.read_range(wrist, yaw)
            depth = self.read_depth(pipe.env.intrinsics)
            s, obs, action = pipe.decide(s, jax.random.fold_in(key, t),
                                         jnp.asarray(wrist, jnp.float32),
                                         jnp.asarray(yaw, jnp.float32), jnp.asarray(depth),
                                         reading, fit_plane=t == 0)
            self.rec.write("decision", vantage_point=t + 1, wrist=np.asarray(s.wrist),
                           yaw=np.asarray(s.yaw), round_trip=np.asarray(reading.round_trip),
                           valid=np.asarray(reading.valid), estimate=np.asarray(s.estimate),
                           estimate_ok=np.asarray(s.estimate_ok), done=np.asarray(s.done),
                           obs=np.asarray(obs), action=np.asarray(action))
            rt = _rt(reading)
            est = xyz_text(np.asarray(s.estimate)) if bool(s.estimate_ok) else "none yet"
            self.log(f"  vp {t + 1:2d}  wrist {xyz_text(wrist)}  round trip {rt:>9}  estimate "
                     f"{est}{'  (stop)' if bool(s.done) else ''}")
            if bool(s.done):
                break
            wrist, yaw = self.move(np.asarray(pipe.target(s, action)), yaw,
                                   f"vantage point {t + 2} (action {int(action)})")
        return s

    # --- retrieval (§5) ------------------------------------------------------------------------

    def grasp_once(self, estimate: np.ndarray, avoid) -> tuple[GraspPose, bool]:
        """View from above `estimate`, plan away from the grasps that just failed (`avoid`:
        centres (K, 3), valid (K,)), and unless the plan is invalid or out of reach, open,
        descend, close and lift; returns (grasp, whether the gripper holds something)."""
        from agents.grasping.planner import grasp_camera_pose, grasp_intrinsics
        cfg = self.cfg
        view_pos, view_rot = grasp_camera_pose(cfg, jnp.asarray(estimate, jnp.float32))
        view_yaw = wrist_yaw(np.asarray(view_rot) @ np.diag([1.0, -1.0, -1.0]))
        view_wrist = np.clip(np.asarray(view_pos) - np.asarray(yaw_matrix(view_yaw)) @ np.asarray(
            cfg.wrist.camera_offset), *wrist_box(cfg))  # near the box's faces: as close as it may
        wrist, yaw = self.move(view_wrist, view_yaw, "pre-grasp view above the estimate (§5)")
        cam_pos, cam_rot = camera_pose(cfg, jnp.asarray(wrist, jnp.float32),
                                       jnp.asarray(yaw, jnp.float32))
        depth = self.read_depth(grasp_intrinsics(cfg))
        g = jax.tree.map(np.asarray, self.planner(depth, cam_pos, cam_rot, estimate, avoid))
        self.rec.write("grasp", centre=g.centre, yaw=g.yaw, width=g.width, quality=g.quality,
                       valid=g.valid)
        self.log(f"  grasp at {xyz_text(g.centre)} m, yaw {math.degrees(float(g.yaw)):.0f}°, width "
                 f"{100 * float(g.width):.1f} cm, quality {float(g.quality):.2f}")
        if not bool(g.valid):
            return g, False
        at, above = self.grasp_wrist(g)
        lo, hi = wrist_box(cfg)
        if np.any(at < lo) or np.any(at > hi):  # e.g. a pixel past the table's edge
            self.log(f"  the grasp needs the wrist at {xyz_text(at)} m, outside the reach box")
            return g, False
        g_yaw = _wrap(float(g.yaw), math.pi)
        self.backend.call("gripper", "open", float(g.width))
        self.move(above, g_yaw, "above the grasp")
        self.move(at, g_yaw, "descend to the grasp (§5)")
        self.backend.call("gripper", "close")
        self.move(above, g_yaw, "lift")
        detected, _ = self.backend.call("gripper", "object_detected")
        return g, bool(detected)

    def grasp_wrist(self, g: GraspPose) -> tuple[np.ndarray, np.ndarray]:
        """(at, above): the wrist with the fingertips at the grasp centre, and lifted by
        `retrieval.lift_height` (at most to the top of the reach box). Yaw and yaw + π are
        the same grasp."""
        r = self.cfg.retrieval
        at = np.asarray(g.centre, np.float64) - np.asarray(
            yaw_matrix(_wrap(float(g.yaw), math.pi))) @ np.asarray(r.fingertip_offset)
        above = at + np.array([0.0, 0.0, r.lift_height])
        above[2] = min(above[2], self.cfg.workspace.reach_upper[2])
        return at, above

    def _geometry(self, wrist: np.ndarray, yaw: float):
        """(fingertip, tx, rx) of the wrist pose (`wrist`, `yaw`), as jax arrays."""
        tx, rx, _ = antennas(self.cfg, jnp.asarray(wrist, jnp.float32),
                             jnp.asarray(yaw, jnp.float32))
        return fingertips(self.cfg, jnp.asarray(wrist, jnp.float32),
                          jnp.asarray(yaw, jnp.float32)), tx, rx

    def verify_hold(self, estimate: np.ndarray) -> bool:
        """Whether the lifted item is the target (§5 Grasping Verification): one of
        `retrieval.verify_readings` readings from the lifted wrist matches the fingertips
        (`rfusion_jax.verify.any_hold_verified`); when none reads, the wrist holds the item
        beside the pile (`retrieval.absent_offset` towards the workspace centre, then a
        quarter turn about the estimate, `envs.retrieval.BESIDE_TURNS`) and the first reading
        there decides (`rfusion_jax.verify.hold_decided`)."""
        from envs.retrieval import BESIDE_TURNS
        from rfusion_jax.verify import any_hold_verified, hold_decided
        cfg, r = self.cfg, self.cfg.retrieval
        wrist, yaw = self.pose()
        readings = _stack([to_range_reading(cfg, self._fresh("ranger", "read", cfg.hardware.epc))
                           for _ in range(r.verify_readings)])
        _, verified = any_hold_verified(readings, *self._geometry(wrist, yaw),
                                        r.verify_tolerance)
        beside = []
        if not bool(jnp.any(readings.valid)):  # the held tag is unreadable: is it held?
            for turn in BESIDE_TURNS:
                self.move(beside_wrist(cfg, estimate, turn), yaw, "hold the item beside the "
                          "pile to range it (§5)")
                reading, at, at_yaw = self.read_range(*self.pose())
                beside.append((reading, *self._geometry(at, at_yaw)))
            _, verified = hold_decided(*(_stack(list(x)) for x in zip(*beside)),
                                       r.verify_tolerance)
        verified = bool(verified)
        self.rec.write("verify", verified=verified, round_trip=np.asarray(readings.round_trip),
                       valid=np.asarray(readings.valid), beside=len(beside))
        return verified

    def set_aside(self) -> None:
        """Puts the held item down at `hardware.set_aside_position`: across at the current
        height, down, open, and back up to the top of the reach box."""
        hw, top = self.cfg.hardware, self.cfg.workspace.reach_upper[2]
        wrist, yaw = self.pose()
        place = np.asarray(hw.set_aside_position, np.float64)
        self.move(np.array([place[0], place[1], wrist[2]]), yaw, "carry the wrong item aside")
        self.move(place, yaw, "put the wrong item down (§5)")
        self.backend.call("gripper", "open", None)
        self.move(np.array([place[0], place[1], top]), yaw, "rise from the set-aside place")
        self.rec.write("set_aside", position=place)
        self.log(f"  not the target: set aside at {xyz_text(place)} m")

    def rerange(self, estimate: np.ndarray, yaw: float) -> bool:
        """A reading from the pre-grasp pose above `estimate` before a retry; whether it says
        the target moved (§5 Recovering from Errors, `rfusion_jax.verify.target_moved`)."""
        from rfusion_jax.verify import target_moved
        cfg = self.cfg
        pregrasp = np.clip(np.asarray(estimate) + [0.0, 0.0, cfg.env.pregrasp_height],
                           cfg.workspace.reach_lower, cfg.workspace.reach_upper)
        self.move(pregrasp, yaw, "re-range above the estimate before a retry (§5)")
        reading, wrist, at_yaw = self.read_range(*self.pose())
        _, tx, rx = self._geometry(wrist, at_yaw)
        moved = bool(target_moved(reading, jnp.asarray(estimate, jnp.float32), tx, rx,
                                  cfg.retrieval.relocalize_tolerance))
        self.rec.write("rerange", round_trip=np.asarray(reading.round_trip),
                       valid=np.asarray(reading.valid), moved=moved)
        self.log(f"  re-range: {_rt(reading)} -> "
                 f"{'the target moved: localize again' if moved else 'still there'}")
        return moved

    def retrieve(self, estimate: np.ndarray) -> tuple[str, int, np.ndarray]:
        """The §5 loop from a localized estimate (as `envs.retrieval.run_retrieval`): grasp
        there, away from the grasps that just lifted nothing; a lifted item is verified by
        ranging: the target ends the loop, a wrong one is set aside. Before each retry the tag
        is re-ranged and, if it moved, localized again (at most `retrieval.max_localizations`
        rounds in all, which also forgets the failed grasps). `retrieval.max_empty_grasps`
        consecutive empty grasps abort; `retrieval.max_picks` grasps give up. Returns
        (status, picks, the last estimate)."""
        r = self.cfg.retrieval
        avoid = _no_avoid(r.max_empty_grasps)
        picks = attempts = empty = 0
        localizations = 1
        while True:
            g, held = self.grasp_once(estimate, avoid)
            attempts += 1
            if not held:
                empty += 1
                if bool(g.valid):  # the newest first; the oldest drops out
                    avoid = (np.concatenate([np.asarray(g.centre, np.float32)[None],
                                             avoid[0][:-1]]),
                             np.concatenate([[True], avoid[1][:-1]]))
                if empty >= r.max_empty_grasps:
                    return f"aborted after {empty} empty grasps", picks, estimate
            else:
                picks, empty, avoid = picks + 1, 0, _no_avoid(r.max_empty_grasps)
                if self.verify_hold(estimate):
                    return "retrieved", picks, estimate
                self.set_aside()
            if attempts >= r.max_picks:
                return f"gave up after {attempts} grasps", picks, estimate
            _, yaw = self.pose()
            if self.rerange(estimate, yaw) and localizations < r.max_localizations:
                estimate = np.asarray(self.search().estimate, np.float64)
                localizations, avoid = localizations + 1, _no_avoid(r.max_empty_grasps)
                self.rec.write("localize", estimate=estimate)

    def run(self, session: str | None = None) -> Outcome:
        """Search, then retrieve; stops the arm on any error (RunAborted says what happened)."""
        s, picks = None, 0
        try:
            state = self._fresh("arm", "safety_state")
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
                status, picks, est = self.retrieve(est)
        except _DryRunDone:
            status = "dry run"
        except BaseException as e:
            note = self.safe_stop()
            what = fault_text(e)
            self.rec.write("error", type=type(e).__name__, message=what, stop=note)
            raise RunAborted(f"{what}; {note}") from e
        vps = int(s.t) if s is not None else 0
        estimate = [float(x) for x in est] if s is not None else []
        self.rec.write("outcome", status=status, picks=picks, vantage_points=vps,
                       estimate=estimate, travelled=self.travelled)
        return Outcome(status, picks, vps, estimate, self.travelled, session)

    def safe_stop(self) -> str:
        """Stops the arm, then the gripper (nothing to stop in a dry run); says whether that
        worked."""
        if self.dry_run:
            return "dry run: nothing was sent"
        try:
            self.backend.call("arm", "stop")
            note = "the arm was stopped"
        except Exception as e:  # the stop itself failed: the operator must act
            note = f"stopping the arm FAILED too ({one_line(e)}); use the emergency stop"
        try:
            self.backend.call("gripper", "stop")
        except Exception as e:
            note += f"; stopping the gripper failed too ({one_line(e)})"
        return note


def fault_text(e: BaseException) -> str:
    """What stopped a run, on one line: a device's error names the device and its address, a
    Ctrl-C says so (and which call it interrupted), anything else (the pipeline, the planner)
    gives its type and message."""
    if isinstance(e, KeyboardInterrupt):
        return " ".join(["interrupted (Ctrl-C)", *map(str, e.args)])
    if isinstance(e, HardwareError):
        return one_line(e, limit=500)
    lines = [line.strip() for line in str(e).splitlines() if line.strip()] or [""]
    # a compiled program's error carries a traceback: its first line and the error it ends in
    return one_line(f"{type(e).__name__}: {' ... '.join(dict.fromkeys([lines[0], lines[-1]]))}",
                    limit=500)


def beside_wrist(cfg: Config, estimate: np.ndarray, turn: float) -> np.ndarray:
    """Where an unreadable hold is ranged from (as `envs.retrieval.RetrievalEnv.absent`):
    `retrieval.absent_offset` from above the estimate towards the workspace centre, turned by
    `turn` about z, at the pre-grasp height, inside the reach box."""
    xy = -np.asarray(estimate[:2], np.float64)
    toward = xy / np.linalg.norm(xy) if np.linalg.norm(xy) > 1e-6 else np.array([1.0, 0.0])
    toward = np.asarray(yaw_matrix(turn))[:2, :2] @ toward
    offset = np.array([*(cfg.retrieval.absent_offset * toward), cfg.env.pregrasp_height])
    return np.clip(np.asarray(estimate, np.float64) + offset, cfg.workspace.reach_lower,
                   cfg.workspace.reach_upper)


def _stack(readings: list[RangeReading]) -> RangeReading:
    return jax.tree.map(lambda *x: jnp.stack(x), *readings)


def _no_avoid(k: int) -> tuple[np.ndarray, np.ndarray]:
    """An empty `avoid` buffer of `k` slots (`agents.grasping.planner.plan_grasp`)."""
    return np.zeros((k, 3), np.float32), np.zeros(k, bool)


def _rt(reading: RangeReading) -> str:
    return f"{float(reading.round_trip):.3f} m" if bool(reading.valid) else "no read"


def _wrap(angle: float, period: float = 2 * math.pi) -> float:
    """`angle` in [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


def xyz_text(v) -> str:
    """A 3-vector as `(+x.xxx, +y.yyy, +z.zzz)` (m, mm resolution) for messages."""
    return "(" + ", ".join(f"{float(x):+.3f}" for x in v) + ")"
