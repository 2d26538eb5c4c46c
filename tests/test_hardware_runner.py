"""The robot loop end to end on the simulated robot, its safety stops, session recordings and
offline replay, and `rfusion run` / `rfusion replay` through the command line."""

import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.retrieval import held_object
from envs.search import yaw_matrix
from hardware.backends import Live, ReplayMismatch
from hardware.interfaces import DepthFrame, SafetyLimit, wrist_yaw
from hardware.pipeline import file_hash, load_pipeline, resample_depth
from hardware.recording import MemoryRecorder, Recorder, decode, encode, read_session
from hardware.runner import RunAborted, Runner
from hardware.safety import check_move, wrist_box
from hardware.session import make_devices, replay_session, robot_config
from hardware.sim import SimRanger
from rfusion_jax.config import load_config
from rfusion_jax.types import GraspPose, Intrinsics

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "checkpoints" / "policy.msgpack"
# small enough for tests: coarse voxels, tiny images; the observation keeps its 16 features
TINY = ["fusion.voxel_size=0.05", "camera.width=16", "camera.height=10", "grasp.crop_size=24",
        "fusion.ransac_hypotheses=8", "fusion.kmeans_iters=3", "fusion.cluster_sample=64",
        "localize.iterations=8", "hardware.sim_bank=data/eval_los_scattered.npz"]


@pytest.fixture(scope="module")
def cfg():
    from agents.search.dqn import load_policy
    policy_cfg, *_ = load_policy(POLICY)
    return robot_config(policy_cfg, load_config(ROOT / "configs" / "default.yaml"), TINY)


@pytest.fixture(scope="module")
def pipeline(cfg):
    p = load_pipeline(cfg, POLICY)
    p.warm_up()
    return p


def _header(cfg, seed=0, grasp=True):
    from rfusion_jax.config import to_dict
    return {"config": to_dict(cfg), "policy": str(POLICY), "policy_sha256": file_hash(POLICY),
            "seed": seed, "robot": "sim", "dry_run": False, "grasp": grasp}


# --- pieces -------------------------------------------------------------------------------------

@pytest.mark.parametrize("src,dst", [
    (Intrinsics.from_fov(64, 40, 65, 40), Intrinsics.from_fov(16, 10, 65, 40)),
    (Intrinsics(848, 480, 600.0, 598.0, 421.3, 239.1), Intrinsics.from_fov(64, 40, 65, 40)),
    (Intrinsics(848, 480, 600.0, 598.0, 421.3, 239.1), Intrinsics.from_fov(24, 24, 40, 40)),
    (Intrinsics.from_fov(16, 10, 65, 40), Intrinsics.from_fov(40, 40, 90, 90))])
def test_resample_depth_matches_a_per_pixel_reference(src, dst):
    depth = np.random.default_rng(0).uniform(0.2, 2.0, (src.height, src.width)).astype(np.float32)
    got = resample_depth(depth, src, dst)
    want = np.zeros((dst.height, dst.width))
    for v in range(dst.height):
        for u in range(dst.width):  # the ray of (u, v), projected into the source image
            x, y = (u - dst.cx) / dst.fx, (v - dst.cy) / dst.fy
            us, vs = round(src.fx * x + src.cx), round(src.fy * y + src.cy)
            if 0 <= us < src.width and 0 <= vs < src.height:
                want[v, u] = depth[vs, us]
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert np.array_equal(resample_depth(depth, src, src), depth)


@pytest.mark.parametrize("change,field", [
    ({"speed": 0.3}, "speed"), ({"acceleration": 5.0}, "acceleration"),
    ({"z": -0.5}, "target z"), ({"x": 0.36}, "target x"), ({"y": float("nan")}, "finite"),
    ({"tilt": 0.01}, "tilts")])
def test_unsafe_moves_are_refused_before_sending(cfg, change, field):
    lo, hi = wrist_box(cfg)
    p = 0.5 * (lo + hi)
    p[2] = lo[2] + change["z"] if "z" in change else p[2]
    p[0] = change.get("x", p[0])
    p[1] = change.get("y", p[1])
    c, s = math.cos(change.get("tilt", 0.0)), math.sin(change.get("tilt", 0.0))
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    check_move(cfg, "arm", "a", 0.5 * (lo + hi), np.eye(3), cfg.hardware.speed,
               cfg.hardware.acceleration)  # the nominal move passes
    with pytest.raises(SafetyLimit, match=f"arm at a: .*{field}"):
        check_move(cfg, "arm", "a", p, rot, change.get("speed", cfg.hardware.speed),
                   change.get("acceleration", cfg.hardware.acceleration))
    # the grasp floor keeps the fingertips min_fingertip_z above the table
    assert lo[2] + cfg.retrieval.fingertip_offset[2] == pytest.approx(
        cfg.hardware.min_fingertip_z)


def test_recording_reads_back_exactly_and_survives_a_torn_last_line(tmp_path):
    rng = np.random.default_rng(0)
    frame = DepthFrame(rng.random((5, 7)).astype(np.float32), Intrinsics.d415(7, 5), 12.5)
    rec = Recorder(tmp_path / "s.jsonl", {"seed": 3})
    rec.write("call", result=frame, args=[np.arange(3.0), 0.1 + 0.2])
    rec.write("outcome", status="retrieved")
    rec.close()
    with open(tmp_path / "s.jsonl", "a") as f:
        f.write('{"kind": "call", "res')  # the run died while writing
    header, events = read_session(tmp_path / "s.jsonl")
    assert header["seed"] == 3 and [e["kind"] for e in events] == ["call", "outcome"]
    back = decode(events[0]["result"], {"DepthFrame": DepthFrame, "Intrinsics": Intrinsics})
    assert back.intrinsics == frame.intrinsics and back.stamp == frame.stamp
    assert np.array_equal(back.depth, frame.depth) and back.depth.dtype == np.float32
    assert decode(events[0]["args"])[1] == 0.1 + 0.2
    with pytest.raises(FileExistsError):  # one file per run, never appended to by another
        Recorder(tmp_path / "s.jsonl", {})
    assert json.loads(json.dumps(encode({"a": np.float32(2.5)}))) == {"a": 2.5}


# --- the loop on the sim robot ------------------------------------------------------------------

def recorded_planner(path):
    """The grasps of a recorded session, in order: replays a run whose planner knew the sim's
    scene (`cover_first_planner`), so the replay checks every other decision and command."""
    _, events = read_session(path)
    shapes = {"centre": (3,), "yaw": (), "width": (), "quality": (), "valid": ()}
    grasps = iter([GraspPose(**{k: jnp.asarray(decode(e[k])).reshape(shape)  # 0-d: (1,) there
                                for k, shape in shapes.items()})
                   for e in events if e["kind"] == "grasp"])
    return lambda depth, cam_pos, cam_rot, estimate, avoid: next(grasps)


NLOS = ["hardware.sim_bank=data/eval_nlos_one_pile.npz", "hardware.sim_scene=2"]


def test_sim_robot_sets_aside_the_covers_then_retrieves_the_nlos_target_and_replays(
        cfg, pipeline, tmp_path):
    """The whole §5 loop through the hardware Protocols on an NLOS pile: each wrong item is
    verified by ranging and put down at the set-aside pose, the tag is re-ranged and localized
    again exactly when the re-range says it moved, and the target comes out last; the replay
    asks for the same calls."""
    cfg = robot_config(cfg, cfg, NLOS)
    devices = make_devices(cfg, "sim", seed=0)
    world = devices["arm"].world
    covers = set(np.flatnonzero(world.scene.active)) - {world.target}
    path = tmp_path / "session.jsonl"
    rec = Recorder(path, _header(cfg))
    out = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 0,
                 planner=cover_first_planner(world), log=lambda m: None).run(str(path))
    rec.close()
    assert out.status == "retrieved" and world.held == world.target and out.picks >= 2
    _, events = read_session(path)
    kinds = [e["kind"] for e in events if e["kind"] in ("verify", "set_aside", "rerange",
                                                        "localize")]
    assert kinds[:3] == ["verify", "set_aside", "rerange"]
    moved = [e["moved"] for e in events if e["kind"] == "rerange"]
    assert kinds.count("localize") == min(sum(moved), cfg.retrieval.max_localizations - 1)
    verdicts = [e["verified"] for e in events if e["kind"] == "verify"]
    assert verdicts == [False] * (out.picks - 1) + [True]
    place = np.asarray(cfg.hardware.set_aside_position)
    put = [e for e in events if e["kind"] == "command" and e["why"].startswith("put the wrong")]
    assert len(put) == out.picks - 1 and all(np.allclose(decode(e["position"]), place)
                                             for e in put)
    aside = [j for j in covers if np.linalg.norm(world.scene.pos[j][:2] - place[:2]) < 0.15]
    assert len(aside) == out.picks - 1  # the covers lie where they were put down
    r = replay_session(path, planner=recorded_planner(path), log=lambda m: None)
    assert r["identical"] and r["decisions"] == len(r["replayed"]) >= out.vantage_points + 8
    # a tampered reading is caught: the loop then asks for other moves than were recorded
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines)
             if '"method": "read"' in line and json.loads(line)["result"]["valid"])
    e = json.loads(lines[k])
    e["result"]["round_trip"] += 0.2
    lines[k] = json.dumps(e)
    path.write_text("\n".join(lines) + "\n")
    try:
        caught = not replay_session(path, planner=recorded_planner(path),
                                    log=lambda m: None)["identical"]
    except ReplayMismatch:
        caught = True
    assert caught, "a changed reading must change a decision or a command"


def test_three_empty_grasps_abort_and_each_retry_avoids_the_ones_that_failed_since_it_localized(
        cfg, pipeline):
    corner = np.array([cfg.workspace.reach_upper[0] - 0.05, cfg.workspace.reach_upper[1] - 0.05,
                       0.02])
    asked = []

    def plan(depth, cam_pos, cam_rot, estimate, avoid):  # nothing lies in that corner
        asked.append((np.asarray(avoid[0]).copy(), np.asarray(avoid[1]).copy()))
        return GraspPose(centre=jnp.asarray(corner - [0.02 * len(asked), 0.0, 0.0]),
                         yaw=jnp.float32(0.0), width=jnp.float32(0.05),
                         quality=jnp.float32(0.9), valid=jnp.asarray(True))

    devices = make_devices(cfg, "sim", seed=3)
    rec = MemoryRecorder()
    out = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 3, planner=plan,
                 log=lambda m: None).run()
    assert out.status == "aborted after 3 empty grasps" and out.picks == 0
    kinds = [e["kind"] for e in rec.events]
    assert kinds.count("rerange") == 2
    # grasp k (1-based) was planned at corner - 0.02 k; a localization forgets the failed ones
    since, want = [], []
    for kind in kinds:
        if kind == "grasp":
            want.append(since[::-1])  # the newest first
            since.append(len(want))
        elif kind == "localize":
            since = []
    assert len(want) == 3 and max(map(len, want)) >= 1  # the scene re-plans beside a failure
    for (centres, valid), failed in zip(asked, want, strict=True):
        assert int(valid.sum()) == len(failed)
        np.testing.assert_allclose(centres[:len(failed)], np.reshape(
            [corner - [0.02 * k, 0, 0] for k in failed], (-1, 3)), atol=1e-6)


def _fail(device, kind):
    """Patches a sim device so that its first reading goes wrong in the way `kind` says."""
    orig = device.frame if hasattr(device, "frame") else device.read

    def stale(*a):
        r = orig(*a)
        return type(r)(**{**r.__dict__, "stamp": r.stamp - 10.0})

    def hang(*a):
        time.sleep(2.0)

    def crash(*a):
        raise OSError("USB transfer failed")

    fn = {"stale": stale, "hang": hang, "crash": crash}[kind]
    setattr(device, "frame" if hasattr(device, "frame") else "read", fn)


@pytest.mark.parametrize("device,kind,message", [
    ("camera", "stale", r"sim camera at sim: frame result is 10\.\d\d s old"),
    ("ranger", "hang", r"sim ranger at sim: read gave no answer within 0\.5 s"),
    ("camera", "crash", r"sim camera at sim: frame failed: OSError: USB transfer failed")])
def test_runner_stops_the_arm_and_names_the_device_on_any_fault(cfg, pipeline, tmp_path,
                                                                 device, kind, message):
    cfg = robot_config(cfg, cfg, ["hardware.call_timeout_s=0.5"])
    devices = make_devices(cfg, "sim", seed=1)
    _fail(devices[device], kind)
    rec = Recorder(tmp_path / "s.jsonl", _header(cfg, 1))
    with pytest.raises(RunAborted, match=message) as e:
        Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 1, log=lambda m: None).run()
    assert "the arm was stopped" in str(e.value) and devices["arm"].stops == 1
    _, events = read_session(tmp_path / "s.jsonl")
    assert events[-1]["kind"] == "error" and events[-1]["stop"] == "the arm was stopped"
    assert not any(e.get("method") == "move_linear" for e in events)
    assert replay_session(tmp_path / "s.jsonl", log=lambda m: None)["identical"]


@pytest.mark.parametrize("failure,message,stops", [
    ("protective_stop", "safety mode PROTECTIVE_STOP during the move .*", 2),
    ("stalled_before", r"safety_state result is 0\.\d\d s old \(limit "
                       r"hardware\.max_staleness_s = 0\.5 s\)", 1)])
def test_runner_stops_a_ur5e_on_a_protective_stop_or_a_stream_whose_clock_stopped(
        cfg, pipeline, monkeypatch, failure, message, stops):
    """Mid-move the driver halts the arm, then the runner stops it; a safety state stamped by an
    RTDE clock that stopped ages past the staleness limit and is refused before the first move
    (the runner stops the arm)."""
    from test_hardware_drivers import BASE_START, FakeController, _fake_rtde

    from hardware.ur5e import UR5eArm
    fake = FakeController(BASE_START, failure=failure if failure != "stalled_before" else None,
                          at=0.2)
    _fake_rtde(monkeypatch, fake.server.port)
    cfg = robot_config(cfg, cfg, ["hardware.host=127.0.0.1",
                                  f"hardware.rtde_port={fake.server.port}",
                                  "hardware.speed=0.25", "hardware.max_speed=0.25"])
    devices = make_devices(cfg, "sim", seed=2)
    devices["arm"] = UR5eArm(cfg)
    if failure == "stalled_before":
        fake.stalled_ts = fake._ts(time.monotonic())
        time.sleep(0.6)
    rec = MemoryRecorder()
    with pytest.raises(RunAborted, match=f"UR5e arm at 127.0.0.1:{fake.server.port}: {message}; "
                       "the arm was stopped"):
        Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 2, log=lambda m: None).run()
    assert fake.commands.count("stopL") == stops  # the driver's halt, then the runner's stop
    devices["arm"].close()
    fake.server.close()


def test_an_unreachable_robot_fails_within_seconds_naming_it_and_its_address(cfg):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bad = robot_config(cfg, cfg, ["hardware.host=127.0.0.1", f"hardware.rtde_port={port}",
                                  "hardware.epc=E280", "hardware.connect_timeout_s=1.0"])
    t0 = time.monotonic()
    with pytest.raises(Exception, match=f"UR5e arm at 127.0.0.1:{port}: unreachable"):
        make_devices(bad, "ur5e", seed=0)
    assert time.monotonic() - t0 < 2.0
    with pytest.raises(ValueError, match="hardware.epc is empty"):
        make_devices(cfg, "ur5e", seed=0)
    with pytest.raises(ValueError, match="the BladeRF ranger is experimental and refused"):
        make_devices(robot_config(bad, bad, ["hardware.ranger=bladerf"]), "ur5e", seed=0)


def test_dry_run_reads_the_devices_prints_the_move_and_sends_none(cfg, pipeline, tmp_path):
    logged = []
    devices = make_devices(cfg, "sim", seed=0)
    start = devices["arm"].world.position.copy()
    rec = Recorder(tmp_path / "dry.jsonl", {**_header(cfg), "dry_run": True})
    out = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 0, dry_run=True,
                 log=logged.append).run()
    assert out.status == "dry run" and np.array_equal(devices["arm"].world.position, start)
    assert any("dry run: would move to" in m and "nothing sent" in m for m in logged)
    _, events = read_session(tmp_path / "dry.jsonl")
    calls = {(e["device"], e["method"]) for e in events if e["kind"] == "call"}
    assert ("arm", "move_linear") not in calls and ("gripper", "activate") not in calls
    assert [e["sent"] for e in events if e["kind"] == "command"] == [False]


# --- the command line ---------------------------------------------------------------------------

def test_rfusion_run_sim_and_replay_through_the_command_line(cfg, pipeline, tmp_path, capsys):
    from rfusion_cli import main
    args = ["run", "--robot", "sim", "--no-grasp", "--out", str(tmp_path)]
    for o in TINY:
        args += ["--set", o]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "localized:" in out and "vp  1" in out
    session = next(tmp_path.glob("session-*-sim-seed0.jsonl"))
    assert f"session: {session}" in out
    assert main(["replay", str(session)]) == 0
    assert "decisions and commands reproduced exactly" in capsys.readouterr().out
    assert main(["run", "--robot", "sim", "--out", str(tmp_path), "--set",
                 "hardware.max_speed=0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hardware.speed" in err[0]


def test_sim_world_matches_the_search_environments_sensing(cfg):
    """The sim camera and ranger give what SearchEnv's step would render and sample."""
    from envs.search import antennas, camera_pose
    from rfusion_jax.camera import render_depth
    from rfusion_jax.rf import sample_range
    devices = make_devices(cfg, "sim", seed=4)
    world = devices["arm"].world
    ws = cfg.workspace
    assert np.all(world.position >= ws.reach_lower) and np.all(world.position <= ws.reach_upper)
    wrist, yaw = jnp.asarray(world.position, jnp.float32), jnp.float32(world.yaw)
    frame = devices["camera"].frame()
    cam_pos, cam_rot = camera_pose(cfg, wrist, yaw)
    want = render_depth(world.scene, cam_pos, cam_rot, frame.intrinsics, cfg.camera.max_range)
    np.testing.assert_allclose(frame.depth, np.asarray(want), atol=1e-5)
    key = jax.random.fold_in(world._key, world._draws + 1)
    tx, rx, axis = antennas(cfg, wrist, yaw)
    r = sample_range(key, jnp.asarray(world.tag, jnp.float32), tx, rx, jnp.asarray(
        world.tag_axis), axis, cfg.rf)
    got = devices["ranger"].read("")
    assert got.round_trip == pytest.approx(float(r.round_trip), abs=1e-6)
    assert got.valid == bool(r.valid)
    np.testing.assert_allclose(devices["arm"].tool_pose().rotation,
                               np.asarray(yaw_matrix(world.yaw)))


def test_a_grasp_beyond_the_reach_box_is_not_attempted(cfg, pipeline):
    """It counts as an empty grasp: the loop aborts after three, having sent none."""
    far = GraspPose(centre=jnp.array([cfg.workspace.reach_upper[0] + 0.05, 0.0, 0.02]),
                    yaw=jnp.float32(0.0), width=jnp.float32(0.05), quality=jnp.float32(0.9),
                    valid=jnp.asarray(True))
    devices = make_devices(cfg, "sim", seed=3)
    rec = MemoryRecorder()
    out = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 3,
                 planner=lambda *a: far, log=lambda m: None).run()
    assert out.status == "aborted after 3 empty grasps"
    opened = [e["args"] for e in rec.events if e["kind"] == "call" and e["method"] == "open"]
    assert opened == [[None]]  # only the opening at the start; the grasp sent nothing



def channel_ranger(world, seed):
    """A BladeRF-like ranger on the sim world: each read sweeps the §6.1 hops over the true
    round trip from the wrist antennas, with a reflection 1.5 m later at 0.4 of the direct
    amplitude, noise, a random sign per hop (the two states not told apart) and one hop below
    the SNR threshold, turned into a reading by the radio's own `sweep_reading`."""
    from envs.search import antennas
    from hardware.bladerf_ranger import hop_frequencies, sweep_reading
    from hardware.ranging import channel_round_trip
    from rfusion_jax.tof import C
    rng, freqs = np.random.default_rng(seed), hop_frequencies()
    # compiled now, as a radio's connection does, not inside the first read's freshness window
    channel_round_trip(world.cfg, freqs[:2], np.ones(2, complex), np.ones(2, bool), True)

    def read(epc):
        tx, rx, _ = (np.asarray(x, np.float64) for x in antennas(
            world.cfg, jnp.asarray(world.position, jnp.float32), world.yaw))
        d = np.linalg.norm(world.tag - tx) + np.linalg.norm(world.tag - rx)
        h = np.exp(-2j * np.pi * freqs * d / C) + 0.4 * np.exp(-2j * np.pi * freqs * (d + 1.5) / C)
        h = rng.choice([-1.0, 1.0], freqs.size) * (h + 0.03 * (rng.normal(size=freqs.size) + 1j
                                                                * rng.normal(size=freqs.size)))
        snrs = np.full(freqs.size, 20.0)
        snrs[rng.integers(freqs.size)] = 0.0
        return sweep_reading(world.cfg, epc, freqs, h, snrs, world.cfg.rf.snr_threshold_db,
                             time.monotonic())

    return read


def test_replay_re_estimates_every_radio_reading_from_its_recorded_channel(cfg, pipeline,
                                                                            tmp_path, capsys):
    """A session whose readings carry a radio's channel: the replay estimates each one again
    through the radio's function under the replay's config; the same config gives the recorded
    round trips (0.1 mm), a changed `channel.*` setting changes them, a corrupted channel is
    refused naming the call and the field."""
    from hardware.session import reestimate_session
    from rfusion_cli import main
    devices = make_devices(cfg, "sim", seed=3)
    devices["ranger"].read = channel_ranger(devices["arm"].world, 3)
    path = tmp_path / "session.jsonl"
    rec = Recorder(path, _header(cfg, 3, grasp=False))
    out = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 3, log=lambda m: None).run()
    rec.close()
    _, events = read_session(path)
    reads = [e for e in events if e.get("method") == "read"]
    assert out.vantage_points >= 2 and all(len(e["result"]["hops"]["shape"]) == 1 for e in reads)
    r = replay_session(path, log=lambda m: None)
    again = r["reestimated"]
    assert r["identical"] and again["count"] == len(reads) and again["validity_changed"] == 0
    assert again["max_abs_diff_m"] <= 1e-4 and again["reproduced"]
    assert all(row["recorded_valid"] for row in again["readings"])
    coarse = reestimate_session(robot_config(cfg, cfg, ["channel.refine_rounds=0"]), events)
    assert coarse["count"] == len(reads) and coarse["max_abs_diff_m"] > 1e-3
    assert not coarse["reproduced"]
    strict = reestimate_session(robot_config(cfg, cfg, ["channel.min_hops=10"]), events)
    assert strict["validity_changed"] == len(reads)  # one hop of each sweep is below threshold
    assert main(["replay", str(path), "--set", "channel.min_hops=10"]) == 0
    printed = capsys.readouterr().out
    assert f"{len(reads)} readings re-estimated from their recorded channels" in printed
    assert f"{len(reads)} changed validity" in printed and "reproduced exactly" in printed
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if '"method": "read"' in line)
    call = sum('"kind": "call"' in line for line in lines[:k + 1])
    for field, value, message in [
            ("channel", np.full(10, np.nan, complex), r"field 'channel' holds \(?nan"),
            ("hops", np.ones(9, bool), r"field 'hops' has shape \(9,\), expected \(10,\)"),
            ("source", "usrp", r"field 'source' is 'usrp'")]:
        e = json.loads(lines[k])
        e["result"][field] = encode(value)
        path.write_text("\n".join(lines[:k] + [json.dumps(e)] + lines[k + 1:]) + "\n")
        with pytest.raises(ValueError, match=rf"call {call} \(ranger\.read\): the recorded "
                           rf"channel cannot be re-estimated: {message}"):
            replay_session(path, log=lambda m: None)


@pytest.mark.parametrize("turns,error", [(True, None), (False, r"stopped 0\.0 cm and 45\.0° "
                                                              r"from the target of 'rotate")])
def test_a_turn_in_place_at_a_box_face_is_checked_against_the_commanded_pose(cfg, pipeline,
                                                                            turns, error):
    """A real arm stops micrometres beyond a clipped face of the reach box: the turn in place
    is commanded at the commanded pose (inside) and the pose reached is judged against it."""
    devices = make_devices(cfg, "sim", seed=5)
    world, arm, ranger = devices["arm"].world, devices["arm"], devices["ranger"]
    world.position[2] = cfg.workspace.reach_upper[2] + 2e-6
    reads = []

    def read(epc):  # the first reading is invalid: the runner turns the gripper (§4.3)
        r = SimRanger.read(ranger, epc)
        reads.append(r)
        return r if len(reads) > 1 else type(r)(**{**r.__dict__, "valid": False})

    def move_linear(position, rotation, speed, acceleration):  # overshoots the top face
        yaw = wrist_yaw(rotation) if turns else world.yaw
        world.move_to(np.asarray(position) + [0.0, 0.0, 2e-6], yaw)

    ranger.read, arm.move_linear = read, move_linear
    rec = MemoryRecorder()
    runner = Runner(cfg, Live(cfg, devices, rec), pipeline, rec, 5, log=lambda m: None)
    if error is None:
        runner.run()
        turn = next(e for e in rec.events if e["kind"] == "command")
        assert turn["why"].startswith("rotate the gripper") and decode(turn["position"])[2] == \
            cfg.workspace.reach_upper[2]
    else:
        with pytest.raises(RunAborted, match=error):
            runner.run()


def test_rfusion_run_against_an_unreachable_robot_fails_before_any_compile_in_one_line(
        tmp_path):
    """Config checks and connections come before the compile: a closed port on loopback (and,
    alongside, a missing EPC) end `rfusion run --robot ur5e` in one line, with nothing compiled
    first. JAX logs every compilation to stderr here (JAX_LOG_COMPILES), so the one-line
    stderr is the proof, not a wall-clock bound."""
    import os
    import socket
    import subprocess
    import sys
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = [sys.executable, str(ROOT / "rfusion_cli.py"), "run", "--robot", "ur5e", "--out",
            str(tmp_path), "--set", "hardware.host=127.0.0.1"]
    env = {**os.environ, "JAX_LOG_COMPILES": "1"}
    runs = [subprocess.Popen(base + extra, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=ROOT, env=env)
            for extra in (["--set", f"hardware.rtde_port={port}", "--set", "hardware.epc=E280"],
                          [])]
    unreachable, no_epc = [(p.wait(timeout=60), p.stderr.read()) for p in runs]
    assert unreachable[0] != 0
    assert unreachable[1].strip().splitlines() == [
        f"rfusion run: error: UR5e arm at 127.0.0.1:{port}: unreachable (Connection refused); "
        "check the cable, power and address"]
    assert no_epc[0] != 0
    assert no_epc[1].strip().splitlines() == [
        "rfusion run: error: hardware.epc is empty: give the target tag's EPC, e.g. --set "
        "hardware.epc=E2801160600002084A3F1A2B"]


def cover_first_planner(world):
    """Stands in for GG-CNN on the sim robot, knowing the scene as it is now: the top-most item
    over the target (the cover first, then the target itself), grasped at its centre at the
    first yaw whose closing line `envs.retrieval.held_object` says holds it."""
    from envs.retrieval import vertical_extent
    r = world.cfg.retrieval
    tops = jax.jit(lambda scene, xy: vertical_extent(scene, xy[None]))
    holds = jax.jit(jax.vmap(lambda scene, g: held_object(scene, g, r.closing_samples,
                                                          r.grip_compliance), (None, 0)))
    yaws = jnp.linspace(0, jnp.pi, 12, endpoint=False)

    def plan(depth, cam_pos, cam_rot, estimate, avoid):
        scene = jax.tree.map(jnp.asarray, world.visible_scene())
        top, _, hit = (np.asarray(x)[:, 0] for x in tops(scene, scene.pos[world.target][:2]))
        slot = int(np.argmax(np.where(hit, top, -np.inf)))
        n = len(yaws)
        tries = GraspPose(centre=jnp.tile(scene.pos[slot], (n, 1)), yaw=yaws,
                          width=jnp.full(n, world.cfg.grasp.stroke), quality=jnp.ones(n),
                          valid=jnp.ones(n, bool))
        ok = np.asarray(holds(scene, tries)) == slot
        i = int(np.argmax(ok))
        return jax.tree.map(lambda x: x[i], tries).replace(valid=jnp.asarray(bool(ok[i])))
    return plan
