"""Simulated stand-ins for the four devices, backed by `envs` (same scenes, same noise models).

A `SimWorld` holds one task of a shipped scene bank (envs/scenes/), the wrist pose and what
the gripper holds; `SimArm`, `SimGripper`, `SimCamera` and `SimRanger` share it. The camera
renders with `rfusion_jax.camera.render_depth` at the configured intrinsics and noise, the
ranger samples `rfusion_jax.rf.sample_range` from the antennas of `envs.search.antennas`, the
start pose is uniform in the reach box with a yaw in [0, π) as in `SearchEnv.reset`: a run of
the sim robot is the same kind of episode as the search environment's, driven through the
hardware Protocols and the runner.

The camera renders `SIM_OVERSAMPLE` times finer than the policy's images, so that the runner
resamples it like a real D415 frame. The gripper holds what `envs.retrieval.held_object` says the
closing fingers hold; that item, and the tag on it, moves with the wrist, and the rest of the
pile re-settles without it (`envs.retrieval.resettle`, MuJoCo's C engine, as the simulated
retrieval loop does). Opening the fingers puts the item down where the wrist is: it falls and
settles with the rest (the set-aside of §5); the target's tag rides on its body throughout
(`envs.retrieval.carry_tag`).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.retrieval import NO_ITEM, carry_tag, held_object, resettle
from envs.scenes import load_bank
from envs.search import antennas, camera_pose, fingertips, yaw_matrix
from hardware.interfaces import DepthFrame, Pose, SafetyState, TagReading, wrist_yaw
from rfusion_jax.camera import render_depth
from rfusion_jax.config import CameraConfig, Config, RetrievalConfig, RFConfig
from rfusion_jax.files import REPO_ROOT
from rfusion_jax.rf import sample_range
from rfusion_jax.types import GraspPose, Intrinsics, Scene

ADDRESS = "sim"
SIM_OVERSAMPLE = 4  # the sim camera's pixels per policy-image pixel, each way


@functools.lru_cache(maxsize=8)
def _kernels(c: CameraConfig, rf: RFConfig, r: RetrievalConfig, intrinsics: Intrinsics):
    """The jitted render, range and hold functions (shared by every world of these sections)."""
    render = jax.jit(lambda scene, cam_pos, cam_rot, k: render_depth(
        scene, cam_pos, cam_rot, intrinsics, c.max_range, k, c.noise_coeff, c.dropout))
    rng = jax.jit(lambda k, tag, tx, rx, tag_axis, axis: sample_range(
        k, tag, tx, rx, tag_axis, axis, rf))
    held = jax.jit(lambda scene, grasp: held_object(scene, grasp, r.closing_samples,
                                                    r.grip_compliance))
    return render, rng, held


class SimWorld:
    """Scene `cfg.hardware.sim_scene` of `cfg.hardware.sim_bank`, its target's tag, the wrist."""

    def __init__(self, cfg: Config, key: jax.Array):
        hw = cfg.hardware
        bank = load_bank(REPO_ROOT / hw.sim_bank)
        if not 0 <= hw.sim_scene < bank.num_scenes:
            raise ValueError(f"hardware.sim_scene = {hw.sim_scene}: {hw.sim_bank} has "
                             f"{bank.num_scenes} scenes")
        scenes, targets = bank.episodes()
        self.cfg, self.target = cfg, int(targets[hw.sim_scene])
        self.items = np.asarray(bank.item[int(scenes[hw.sim_scene])])
        task = bank.task(int(scenes[hw.sim_scene]), self.target)
        self.scene = jax.tree.map(np.asarray, task.scene)
        self.tag = np.asarray(task.tag, np.float64)
        self.tag_axis = np.asarray(task.tag_axis)
        k_pose, k_yaw, self._key = jax.random.split(key, 3)
        ws = cfg.workspace
        self.position = np.asarray(jax.random.uniform(
            k_pose, (3,), minval=jnp.asarray(ws.reach_lower), maxval=jnp.asarray(ws.reach_upper)),
            np.float64)
        self.yaw = float(jax.random.uniform(k_yaw, (), maxval=jnp.pi))
        self.held: int | None = None
        self.opening = cfg.hardware.gripper_stroke
        c = cfg.camera
        self.intrinsics = Intrinsics.from_fov(SIM_OVERSAMPLE * c.width, SIM_OVERSAMPLE * c.height,
                                              c.hfov_deg, c.vfov_deg)
        self._draws = 0
        self._render, self._range, self._held = _kernels(cfg.camera, cfg.rf, cfg.retrieval,
                                                         self.intrinsics)
        self._warm_up()

    def _warm_up(self) -> None:
        """Compiles the kernels now rather than inside a device call's watchdog."""
        SimCamera(self).frame()
        SimRanger(self).read("")
        self.grasp()
        self.held, self.opening, self._draws = None, self.cfg.hardware.gripper_stroke, 0

    def key(self) -> jax.Array:
        """A fresh key for the next noisy reading."""
        self._draws += 1
        return jax.random.fold_in(self._key, self._draws)

    def fingertip(self) -> np.ndarray:
        return np.asarray(fingertips(self.cfg, jnp.asarray(self.position), self.yaw), float)

    def visible_scene(self) -> Scene:
        """The scene without what the gripper holds (it is out of the pile)."""
        active = self.scene.active.copy()
        if self.held is not None:
            active[self.held] = False
        return self.scene.replace(active=active)

    def move_to(self, position: np.ndarray, yaw: float) -> None:
        shift = np.asarray(position, np.float64) - self.position
        if self.held is not None:  # the held item and its tag ride along
            pos = self.scene.pos.copy()
            pos[self.held] += shift
            self.scene = self.scene.replace(pos=pos)
            if self.held == self.target:
                self.tag = self.tag + shift
        self.position, self.yaw = np.asarray(position, np.float64), float(yaw)

    def settle(self) -> None:
        """The pile (without what the gripper holds) comes to rest; the target's tag rides on
        its body."""
        scene = self.visible_scene()
        t = self.target
        pos0, rot0 = np.asarray(scene.pos)[t], np.asarray(scene.rot)[t]
        settled = resettle(scene, self.items, self.cfg, self.cfg.retrieval.settle_steps)
        if self.held != t:
            self.tag, self.tag_axis = carry_tag(self.tag, self.tag_axis, pos0, rot0,
                                                np.asarray(settled.pos)[t],
                                                np.asarray(settled.rot)[t])
        active = np.asarray(settled.active).copy()
        if self.held is not None:
            active[self.held] = True
        self.scene = settled.replace(active=active)

    def grasp(self) -> None:
        """Closes the fingers from the current opening: holds what `envs.retrieval.held_object`
        says they hold, if anything; the rest settles without it."""
        closing = GraspPose(centre=jnp.asarray(self.fingertip(), jnp.float32),
                            yaw=jnp.asarray(self.yaw, jnp.float32),
                            width=jnp.asarray(self.opening, jnp.float32),
                            quality=jnp.ones(()), valid=jnp.ones((), bool))
        held = int(self._held(self.scene, closing))
        self.held = None if held == NO_ITEM else held
        if self.held is None:
            self.opening = 0.0
            return
        self.opening = min(self.opening, 2.0 * float(np.min(self.scene.size[held])))
        self.settle()  # the fingers stop on the item (about its smallest extent); it is out

    def release(self) -> None:
        """Opening the fingers puts down what they hold, where it is: it settles."""
        if self.held is not None:
            self.held = None
            self.settle()


class SimArm:
    """The arm: moves are instantaneous and exact; `stops` counts stop commands."""

    name, address = "sim arm", ADDRESS

    def __init__(self, world: SimWorld):
        self.world, self.stops = world, 0

    def tool_pose(self) -> Pose:
        w = self.world
        return Pose(w.position.copy(), np.asarray(yaw_matrix(w.yaw), np.float64),
                    time.monotonic())

    def move_linear(self, position, rotation, speed, acceleration) -> None:
        self.world.move_to(np.asarray(position), wrist_yaw(np.asarray(rotation)))

    def stop(self) -> None:
        self.stops += 1

    def safety_state(self) -> SafetyState:
        return SafetyState("NORMAL", True, time.monotonic())

    def close(self) -> None:
        pass


class SimGripper:
    """The 2F-85: closing holds what lies between the fingers (see `SimWorld.grasp`)."""

    name, address = "sim gripper", ADDRESS

    def __init__(self, world: SimWorld):
        self.world, self.active = world, False

    def activate(self) -> None:
        self.active = True

    def open(self, width: float | None = None) -> None:
        stroke = self.world.cfg.hardware.gripper_stroke
        self.world.release()
        self.world.opening = stroke if width is None else float(np.clip(width, 0.0, stroke))

    def close(self) -> None:
        self.world.grasp()

    def stop(self) -> None:
        pass

    def width(self) -> float:
        return float(self.world.opening)

    def object_detected(self) -> bool:
        return self.world.held is not None

    def shutdown(self) -> None:
        pass


class SimCamera:
    """The D415 stand-in: `render_depth` from the wrist camera's pose, with the config's noise."""

    name, address = "sim camera", ADDRESS

    def __init__(self, world: SimWorld):
        self.world = world

    def intrinsics(self) -> Intrinsics:
        return self.world.intrinsics

    def frame(self) -> DepthFrame:
        w = self.world
        cam_pos, cam_rot = camera_pose(w.cfg, jnp.asarray(w.position, jnp.float32),
                                       jnp.asarray(w.yaw, jnp.float32))
        depth = w._render(w.visible_scene(), cam_pos, cam_rot, w.key())
        return DepthFrame(np.asarray(depth), w.intrinsics, time.monotonic())


class SimRanger:
    """The ranger stand-in: one `sample_range` of the target's tag from the wrist antennas."""

    name, address, dwell_s = "sim ranger", ADDRESS, 0.0

    def __init__(self, world: SimWorld):
        self.world = world

    def read(self, epc: str) -> TagReading:
        w = self.world
        tx, rx, axis = antennas(w.cfg, jnp.asarray(w.position, jnp.float32),
                                jnp.asarray(w.yaw, jnp.float32))
        r = w._range(w.key(), jnp.asarray(w.tag, jnp.float32), tx, rx, w.tag_axis, axis)
        return TagReading(epc, float(r.round_trip), float(r.snr_db), bool(r.valid),
                          time.monotonic())

    def close(self) -> None:
        pass
