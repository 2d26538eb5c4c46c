"""The bodies of `rfusion run`, `rfusion replay`, `rfusion calibrate` (hand-eye),
`rfusion calibrate-gripper` and `rfusion calibrate-llrp` (rfusion_cli.py only registers them)."""

from __future__ import annotations

from pathlib import Path

MAX_CAMERA_TILT_DEG = 3.0  # beyond this the top-down camera model of training no longer holds
MAX_CAMERA_ROLL_DEG = 3.0  # likewise for an image turned about the optical axis
XLA_CACHE = Path("~/.cache/rfusion-jax/xla")  # compiled programs kept between runs


def use_compilation_cache() -> None:
    """Keeps compiled programs between runs in `XLA_CACHE` (docs/architecture.md §5: a second
    compile of the same program takes seconds, not tens), unless a cache directory is set
    already."""
    import jax
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(XLA_CACHE.expanduser()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def add_commands(sub, root: Path) -> None:
    """Adds the five sub-commands to the `rfusion` parser's `sub`."""
    run = sub.add_parser("run", help="search for and retrieve the tagged target with the robot "
                         "(or its simulation), recording the session")
    run.add_argument("--robot", required=True, choices=["sim", "ur5e"],
                     help="'sim': the simulated stand-ins; 'ur5e': the real robot of §6.1")
    _robot_config_args(run, root, "the robot's config: its workspace, wrist, grasp, retrieval "
                       "and hardware sections are used, the rest comes from the policy")
    run.add_argument("--policy", type=Path, default=root / "checkpoints" / "policy.msgpack",
                     help="policy file (default: the shipped one)")
    run.add_argument("--seed", type=int, default=0,
                     help="PRNG seed of the pipeline and the sim (default: %(default)s)")
    run.add_argument("--out", type=Path, default=Path("runs/sessions"),
                     help="directory of the session recording (default: %(default)s)")
    run.add_argument("--dry-run", action="store_true",
                     help="connect and read the devices, print the planned moves, send none")
    run.add_argument("--no-grasp", dest="grasp", action="store_false",
                     help="stop after localization (no GG-CNN needed)")
    run.set_defaults(func=cmd_run)

    rep = sub.add_parser("replay", help="re-run a recorded session offline and check that it "
                         "reproduces the same decisions")
    rep.add_argument("session", type=Path, help="a session .jsonl written by 'rfusion run'")
    rep.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override one value of the recorded config, e.g. --set "
                          "channel.refine_rounds=0: every radio reading is estimated again from "
                          "its recorded channel under it (repeatable)")
    rep.set_defaults(func=cmd_replay)

    cal = sub.add_parser("calibrate", help="hand-eye calibration of the wrist camera (OpenCV)")
    cal.add_argument("--poses", type=Path, required=True,
                     help="JSON of flange-in-base and board-in-camera pose pairs")
    cal.add_argument("--out", type=Path, required=True, help="YAML fragment to write")
    cal.add_argument("--config", type=Path, default=root / "configs" / "default.yaml",
                     help="config whose wrist antenna offsets go into the output (default: "
                          "%(default)s)")
    cal.add_argument("--method", default="tsai",
                     choices=["tsai", "park", "horaud", "andreff", "daniilidis"],
                     help="OpenCV hand-eye method (default: %(default)s)")
    cal.set_defaults(func=cmd_calibrate)

    grip = sub.add_parser("calibrate-gripper", help="measure the Robotiq 2F-85's open and "
                          "closed end stops (POS) for hardware.gripper_open_pos/closed_pos")
    _robot_config_args(grip, root)
    grip.set_defaults(func=cmd_calibrate_gripper)

    llrp = sub.add_parser("calibrate-llrp", help="measure the LLRP reader's phase offset on "
                          "every channel from a tag at a measured round trip")
    _robot_config_args(llrp, root)
    llrp.add_argument("--round-trip", type=float, required=True,
                      help="‖tag − tx‖ + ‖tag − rx‖ of the tag as it is held (m), measured")
    llrp.add_argument("--dwells", type=int, default=10,
                      help="read dwells to average; every channel must be read (default: "
                           "%(default)s)")
    llrp.add_argument("--out", type=Path, required=True,
                      help="JSON table to write; name it in hardware.llrp_phase_calibration")
    llrp.set_defaults(func=cmd_calibrate_llrp)


def _robot_config_args(p, root: Path, what: str = "the robot's config") -> None:
    p.add_argument("--config", type=Path, default=root / "configs" / "default.yaml",
                   help=f"{what} (default: %(default)s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set hardware.host=192.168.1.10 "
                        "(repeatable)")


def cmd_run(args) -> int:
    from hardware.session import run_robot
    use_compilation_cache()
    print(f"rfusion run --robot {args.robot}{' (dry run)' if args.dry_run else ''}: "
          f"policy {args.policy}, seed {args.seed}", flush=True)
    out = run_robot(args.robot, args.config, args.overrides, args.policy, args.seed, args.out,
                    dry_run=args.dry_run, grasp=args.grasp,
                    log=lambda m: print(m, flush=True))
    print(f"{out.status}: {out.vantage_points} vantage points, estimate "
          f"({', '.join(f'{x:+.3f}' for x in out.estimate)}) m, {out.picks} picks, travelled "
          f"{out.travelled:.2f} m")
    print(f"session: {out.session}")
    return 0


def cmd_replay(args) -> int:
    from hardware.session import replay_session
    use_compilation_cache()
    r = replay_session(args.session, log=lambda m: None, overrides=args.overrides)
    print(reestimate_text(r["reestimated"]))
    if not args.overrides and not r["reestimated"]["reproduced"]:
        print("warning: under the recorded config the re-estimates are not the recorded round "
              "trips: the estimator has changed since the session was recorded")
    if r["identical"]:
        upto = f" up to where the session stopped ({r['stopped']})" if r["stopped"] else ""
        print(f"replay of {r['session']}: all {r['decisions']} decisions and commands "
              f"reproduced exactly{upto}")
        return 0
    i = r["first_difference"]
    rec = r["recorded"][i] if i < len(r["recorded"]) else None
    got = r["replayed"][i] if i < len(r["replayed"]) else None
    print(f"replay of {r['session']}: decision {i + 1} differs: recorded "
          f"{(rec or {}).get('kind')}, replayed {(got or {}).get('kind')}")
    return 1


def reestimate_text(summary: dict) -> str:
    """One line on the readings re-estimated from their recorded channels
    (`hardware.session.reestimate_session`)."""
    if not summary["count"]:
        return "no reading carries a radio's channel: nothing re-estimated"
    diff = summary["max_abs_diff_m"]
    most = "no reading valid both times" if diff is None else \
        f"max |recorded - re-estimated| round trip {1000 * diff:.2f} mm"
    return (f"{summary['count']} readings re-estimated from their recorded channels: {most}, "
            f"{summary['validity_changed']} changed validity")


def cmd_calibrate(args) -> int:
    from hardware.calibrate import run_calibration
    from rfusion_jax.config import load_config
    cal, out = run_calibration(args.poses, args.out, args.method, load_config(args.config).wrist)
    print(f"camera_offset ({', '.join(f'{x:+.4f}' for x in cal.camera_offset)}) m in the wrist "
          f"frame; optical axis tilted {cal.tilt_deg:.2f}°, rolled {cal.roll_deg:.2f}° about "
          f"itself; residual {1000 * cal.residual_m:.1f} mm, {cal.residual_deg:.2f}° over the "
          f"poses; conditioning {cal.conditioning:.2f}")
    if cal.tilt_deg > MAX_CAMERA_TILT_DEG:
        print(f"warning: more than {MAX_CAMERA_TILT_DEG:g}° of tilt: re-mount the camera "
              "square to the flange (the pipeline assumes it looks straight down)")
    if abs(cal.roll_deg) > MAX_CAMERA_ROLL_DEG:
        print(f"warning: more than {MAX_CAMERA_ROLL_DEG:g}° of roll: turn the camera on its "
              "mount until its image rows run along the wrist's y axis")
    print(f"wrote {out}: its wrist section goes into the robot's --config file")
    return 0



def cmd_calibrate_gripper(args) -> int:
    from hardware.robotiq import RobotiqGripper
    from rfusion_jax.config import load_config
    gripper = RobotiqGripper(load_config(args.config, args.overrides))
    try:
        open_pos, closed_pos = gripper.calibrate()
    finally:
        gripper.shutdown()
    print(f"end stops: open POS {open_pos}, closed POS {closed_pos}; put them in the robot's "
          f"config: --set hardware.gripper_open_pos={open_pos} --set "
          f"hardware.gripper_closed_pos={closed_pos}")
    return 0


def cmd_calibrate_llrp(args) -> int:
    from hardware.llrp_ranger import calibrate_reader
    from rfusion_jax.config import load_config
    if not 0.0 < args.round_trip <= 10.0:
        raise ValueError(f"--round-trip must be in (0, 10] m, got {args.round_trip:g}")
    if args.dwells < 1:
        raise ValueError(f"--dwells must be at least 1, got {args.dwells}")
    out, channels = calibrate_reader(load_config(args.config, args.overrides), args.round_trip,
                                     args.out, args.dwells)
    print(f"wrote {out}: phase offsets of {channels} channels; set "
          f"hardware.llrp_phase_calibration to it (and hardware.range_offset to 0)")
    return 0
