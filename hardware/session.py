"""Robot sessions: the checks and connections before a run, `rfusion run` (`run_robot`: connect
every device, compile, run the loop once and record it) and `rfusion replay` (`replay_session`:
the same loop on the recorded readings, every decision compared, and every radio reading's
round trip estimated again from its recorded channel, `reestimate_session`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from agents.search.dqn import policy_config
from hardware.backends import RECORDED_TYPES, Live, Replay, ReplayMismatch
from hardware.pipeline import file_hash, load_pipeline, load_planner
from hardware.ranging import reestimate
from hardware.recording import MemoryRecorder, Recorder, SessionError, decode, read_session
from hardware.runner import Outcome, RunAborted, Runner, xyz_text
from hardware.safety import wrist_box
from rfusion_jax.config import Config

REPRODUCED_M = 1e-4  # a re-estimate this close to the recorded round trip reproduces it
DECISION_KINDS = ("decision", "command", "grasp", "verify", "set_aside", "rerange", "localize",
                  "outcome")


def check_robot(cfg: Config, robot: str) -> None:
    """Refuses, before anything connects or compiles, a config that `robot` cannot run."""
    if robot not in ("sim", "ur5e"):
        raise ValueError(f"--robot must be 'sim' or 'ur5e', got {robot!r}")
    if robot == "ur5e" and cfg.hardware.ranger == "bladerf":
        raise ValueError("hardware.ranger = bladerf: the BladeRF ranger is experimental and "
                         "refused until a test on recorded samples shows a sane round trip "
                         "(hardware/bladerf_ranger.py lists what it lacks); use "
                         "hardware.ranger=llrp")
    lo, hi = wrist_box(cfg)
    place = np.asarray(cfg.hardware.set_aside_position)
    if np.any(place < lo) or np.any(place > hi):
        raise ValueError(f"hardware.set_aside_position {xyz_text(place)} m is outside the "
                         f"wrist's box {xyz_text(lo)}-{xyz_text(hi)} (reach box and "
                         "hardware.min_fingertip_z)")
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


def robot_config(policy_cfg: Config, robot_cfg: Config, overrides=()) -> Config:
    """The policy's config (what it was trained with) with the robot's own sections
    (`workspace`, `wrist`, `grasp`, `retrieval`, `hardware`) from the robot's config, then
    `overrides`."""
    from rfusion_jax.config import with_sections
    return with_sections(policy_cfg, robot_cfg,
                         ("workspace", "wrist", "grasp", "retrieval", "hardware"), overrides)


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


def reestimate_session(cfg: Config, events: list[dict], path="session") -> dict:
    """Every ranger reading of a recording that keeps a radio's channel
    (`TagReading.source`), estimated again under `cfg` by `hardware.ranging.reestimate`, the
    function the radio ran: {"readings": per reading {"call", "recorded", "reestimated" (round
    trips, m, 0 where invalid), "recorded_valid", "reestimated_valid"}, "count", "max_abs_diff_m"
    (over the readings valid both times, None if none), "validity_changed", "reproduced" (no
    validity changed, none further than `REPRODUCED_M`)}. A recorded channel that cannot be
    re-estimated raises SessionError naming the file, the call and the field."""
    rows = []
    calls = [e for e in events if e["kind"] == "call"]
    for i, e in enumerate(calls):
        if (e["device"], e["method"]) != ("ranger", "read") or "result" not in e:
            continue
        try:
            recorded = decode(e["result"], RECORDED_TYPES)
            again = reestimate(cfg, recorded)
        except (TypeError, ValueError) as err:  # a field missing, unknown or wrong
            raise SessionError(f"{path}: call {i + 1} (ranger.read): the recorded channel "
                               f"cannot be re-estimated: {err}") from None
        if again is None:
            continue
        rows.append({"call": i + 1, "recorded": float(recorded.round_trip),
                     "reestimated": float(again.round_trip),
                     "recorded_valid": bool(recorded.valid),
                     "reestimated_valid": bool(again.valid)})
    both = [abs(r["reestimated"] - r["recorded"]) for r in rows
            if r["recorded_valid"] and r["reestimated_valid"]]
    changed = sum(r["recorded_valid"] != r["reestimated_valid"] for r in rows)
    return {"readings": rows, "count": len(rows), "max_abs_diff_m": max(both) if both else None,
            "validity_changed": changed,
            "reproduced": changed == 0 and max(both, default=0.0) <= REPRODUCED_M}


def replay_session(path, planner=None, log: Callable[[str], None] = print,
                   overrides=()) -> dict:
    """`rfusion replay`: re-runs the recorded session offline through the same loop and
    compares every decision (actions, estimates, grasp, outcome) with the recorded ones, under
    the recorded config with `overrides` (dotted `KEY=VALUE`).

    A session that stopped on an error is replayed up to where it stopped (`stopped` says
    why); where that was outside the devices (the pipeline, Ctrl-C) the replay makes the
    decision the session could not, and sends nothing after it (`backends.RecordingEnds`).

    Before the loop runs, every radio reading is estimated again from its recorded channel
    under the replay's config (`reestimate_session`, its summary under `reestimated`): the
    same config gives the recorded round trips; a changed `channel.*` setting shows what it
    changes. The loop itself is fed the recorded readings, so that its decisions are compared
    with the recorded ones; readings without a channel (the simulated ranger) are only fed."""
    from rfusion_jax.config import config_from_dict
    header, events = read_session(path)
    cfg = config_from_dict(header["config"], tuple(overrides))
    reestimated = reestimate_session(cfg, events, path)
    policy = Path(header["policy"])
    if not policy.exists() or file_hash(policy) != header["policy_sha256"]:
        raise ReplayMismatch(f"{path}: the recorded policy {policy} is missing or has changed "
                             "(sha256 differs)")
    if header["grasp"] and planner is None and any(e["kind"] == "grasp" for e in events):
        planner = load_planner(cfg)
    recorder, backend = MemoryRecorder(), Replay(events)
    runner = Runner(cfg, backend, load_pipeline(cfg, policy), recorder, header["seed"],
                    header["dry_run"], planner if header["grasp"] else None, log)
    aborted = False
    try:
        runner.run()
    except RunAborted as e:
        if isinstance(e.__cause__, ReplayMismatch):
            raise e.__cause__ from None
        aborted = True
    recorded = [e for e in events if e["kind"] in DECISION_KINDS]
    replayed = [e for e in recorder.events if e["kind"] in DECISION_KINDS]
    compared = replayed[:len(recorded)] if backend.stopped is not None and aborted else replayed
    strip = lambda e: {k: v for k, v in e.items() if k != "wall"}
    first = next((i for i, (a, b) in enumerate(zip(recorded, compared)) if strip(a) != strip(b)),
                 None)
    if first is None and len(recorded) != len(compared):
        first = min(len(recorded), len(compared))
    return {"session": str(path), "decisions": len(recorded), "identical": first is None,
            "first_difference": first, "recorded": recorded, "replayed": replayed,
            "stopped": backend.stopped, "reestimated": reestimated}
