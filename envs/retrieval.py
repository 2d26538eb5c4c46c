"""The retrieval loop of §5 in simulation: grasp, lift, verify by ranging, declutter, recover.

    env = RetrievalEnv(cfg)
    state = env.reset(task, items, target, estimate)     # after a localization round
    state, events = run_retrieval(env, key, state, localize, view, plan)
    metrics = episode_metrics(state)

One grasp (`RetrievalEnv.execute`): the gripper moves above the estimate in x-y, the wrist
camera captures depth (`capture`), the planner returns a `GraspPose`; the fingers descend to the
grasp centre and close along the closing line (`held_object`: the top-most item over the line,
held when the line at the grasp height crosses it and the open fingertips clear it, i.e. it
fits the opening); a held item is lifted out and MuJoCo's C engine re-settles what remains
(`resettle`; the target's tag moves with its body). Then (`run_retrieval`) the held item is
ranged while lifted: a held target reads a round trip close to the antenna-to-fingertip one
(`rfusion_jax.verify.hold_verified`) and ends the episode; a wrong item is set aside outside the
workspace. Before every retry the robot ranges again from the pre-grasp pose; a reading far
from the estimate's round trip (`rfusion_jax.verify.target_moved`), or a planner that found
nothing to grasp at the estimate (`nothing_to_grasp`), triggers another localization round.
Three consecutive grasps that lift nothing abort the episode (§9.5); until then each retry
avoids the places that just failed: the planner gets the centres of the empty grasps since the
last lift or localization round (`RetrievalState.avoid`).

Physics choice: the re-settle runs host-side between jitted steps on MuJoCo's C engine
(`envs.scenes.settle` with the 'rollout' backend), whatever the accelerator. It is one scene at
a time between grasps, where the C engine is 50-100x faster than MJX on a CPU
(docs/architecture.md §5) and where MJX would recompile for every new set of remaining items.
The geometry (which item the fingers hold, depth images, readings) is jitted once per
environment.

`run_mechanical_search` is the vision-only baseline on the same physics (§9.3, [5]): no RF;
remove the top item of the largest pile until the target is visible from above, then grasp it.

Layering: this module imports `rfusion_jax` and `envs` only; localization and grasp planning
come in as callables (`agents/evaluation/retrieval.py` builds them from the policy and GG-CNN).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.scenes import LIBRARY, in_workspace, scene_model, settle, target_visibility, top_height
from envs.search import Task, antennas, fingertips, range_with_rotation, yaw_matrix
from rfusion_jax.camera import intrinsics_from_config, ray_geom, render_depth
from rfusion_jax.config import Config, ConfigError
from rfusion_jax.rf import sample_range
from rfusion_jax.types import GraspPose, Intrinsics, RangeReading, Scene, pytree_dataclass
from rfusion_jax.verify import any_hold_verified, hold_decided, target_moved

_RAY_TOP, _RAY_BOTTOM = 2.0, -1.0  # vertical rays start above / below everything (m)
NO_ITEM = -1
# An unreadable hold is ranged from beside the pile towards the workspace centre, then a quarter
# turn about the estimate: a tag in the pile unreadable from one side may read from the other.
BESIDE_TURNS = (0.0, np.pi / 2)


# --- Which item the closing fingers hold (pure, jittable) ---------------------------------------

def closing_line(grasp: GraspPose, samples: int, compliance: float = 0.0) -> jax.Array:
    """(samples, 3) points from one open fingertip to the other: centre ± (width +
    compliance)/2 along (cos yaw, sin yaw, 0), at the grasp height."""
    s = jnp.linspace(-0.5, 0.5, samples) * (grasp.width + compliance)
    u = jnp.stack([jnp.cos(grasp.yaw), jnp.sin(grasp.yaw), jnp.zeros_like(grasp.yaw)])
    return grasp.centre + s[:, None] * u


def vertical_extent(scene: Scene, xy: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Top and bottom z (M, P) of every slot along the vertical line through each of the
    points xy (P, 2), and whether that line meets the slot (inactive slots never do)."""
    def one_slot(geom_type, size, pos, rot, active):
        def one_point(p):
            o_top = jnp.array([p[0], p[1], _RAY_TOP])
            o_bot = jnp.array([p[0], p[1], _RAY_BOTTOM])
            down = ray_geom(geom_type, size, rot.T @ (o_top - pos), rot.T @ jnp.array(
                [0.0, 0.0, -1.0]))
            up = ray_geom(geom_type, size, rot.T @ (o_bot - pos), rot.T @ jnp.array(
                [0.0, 0.0, 1.0]))
            return _RAY_TOP - down, _RAY_BOTTOM + up, jnp.isfinite(down) & jnp.isfinite(up)
        top, bottom, hit = jax.vmap(one_point)(xy)
        return top, bottom, hit & active
    return jax.vmap(one_slot)(scene.geom_type, scene.size, scene.pos, scene.rot, scene.active)


def held_object(scene: Scene, grasp: GraspPose, samples: int,
                compliance: float = 0.0) -> jax.Array:
    """() int32 slot the closing fingers hold, or NO_ITEM (-1).

    The fingers descend on both sides of the closing line (`closing_line`) to the grasp height
    and close. The first item they meet is the top-most one over the line (the highest surface
    above the grasp height along it). It is held when it spans the closing line, i.e. the line
    at the grasp height passes through it (else the fingers stopped on it, or closed under
    nothing), and fits the opening: neither open fingertip lies inside it, the fingertips
    standing `compliance` further apart than `grasp.width` (`retrieval.grip_compliance`). An
    invalid grasp holds nothing.
    """
    line = closing_line(grasp, samples, compliance)
    top, bottom, hit = vertical_extent(scene, line[:, :2])            # (M, P)
    z = grasp.centre[2]
    over = hit & (top > z)                                            # in the fingers' way
    inside = hit & (top >= z) & (bottom <= z)                         # on the closing line
    height = jnp.max(jnp.where(over, top, -jnp.inf), axis=1)          # (M,)
    first = jnp.argmax(height)
    spans = jnp.any(inside[first])
    fits = ~inside[first, 0] & ~inside[first, -1]
    ok = grasp.valid & jnp.isfinite(height[first]) & spans & fits
    return jnp.where(ok, first, NO_ITEM).astype(jnp.int32)


# --- Physics: lift an item out, re-settle the rest (host-side, MuJoCo C) -----------------------

def resettle(scene: Scene, items: np.ndarray, cfg: Config, steps: int) -> Scene:
    """The scene after its active items, released at rest from their poses, settle for
    `steps` physics steps (MuJoCo's C engine); items that leave the workspace turn inactive.

    `items` (M,) holds each slot's LIBRARY index (mass, friction; the slot's geom type and size
    must be that item's). Inactive slots are left as they are.
    """
    active = np.flatnonzero(np.asarray(scene.active))
    pos, rot = np.array(scene.pos, np.float32), np.array(scene.rot, np.float32)
    if len(active) == 0:
        return scene
    for j in active:
        want = LIBRARY[int(items[j])]
        if int(scene.geom_type[j]) != want.geom_type:
            raise ValueError(f"slot {j}: geom type {int(scene.geom_type[j])} is not item "
                             f"{want.name!r}'s {want.geom_type}")
    model, qpos, _ = scene_model(scene, items, cfg)
    q, _ = settle([model], qpos[None], steps, backend="rollout")
    data = mujoco.MjData(model)
    data.qpos[:] = q[0]
    mujoco.mj_kinematics(model, data)
    pos[active] = data.geom_xpos[1:]                                  # geom 0 is the table
    rot[active] = data.geom_xmat[1:].reshape(-1, 3, 3)
    still = np.asarray(scene.active).copy()
    still[active] = in_workspace(pos[active].astype(float), cfg)
    return scene.replace(pos=pos, rot=rot, active=still)


def carry_tag(tag: np.ndarray, tag_axis: np.ndarray, pos0, rot0, pos1, rot1):
    """The tag's position and dipole axis after its body moved from (pos0, rot0) to
    (pos1, rot1): rigid motion p1 + R1 R0ᵀ (tag − p0).

    Args:
      tag: (3,) tag position before the move (m, world).
      tag_axis: (3,) the tag's dipole axis before the move.
      pos0: (3,) the body's position before (m).
      rot0: (3, 3) the body's world-from-geom rotation before.
      pos1: (3,) the body's position after (m).
      rot1: (3, 3) the body's world-from-geom rotation after.

    Returns:
      (tag, tag_axis): (3,) float64 position (m) and (3,) axis after the move.
    """
    rel = np.asarray(rot1, float) @ np.asarray(rot0, float).T
    return (np.asarray(pos1, float) + rel @ (np.asarray(tag, float) - np.asarray(pos0, float)),
            rel @ np.asarray(tag_axis, float))


# --- The episode state and its bookkeeping -----------------------------------------------------

@pytree_dataclass
class RetrievalState:
    """One retrieval episode between grasps (host-side: numpy arrays and Python scalars)."""

    task: Task               # the scene now (poses after every lift) and the target's tag
    items: np.ndarray        # (M,) int32 LIBRARY index of each slot, -1 unused
    target: int              # the target's slot
    estimate: np.ndarray     # (3,) current estimate of the tag's position
    yaw: float               # gripper yaw at the pre-grasp pose
    picks: int               # grasps that lifted an item (§8.3's denominator)
    attempts: int            # every grasp
    empty_streak: int        # consecutive grasps that lifted nothing (§9.5)
    avoid_centres: np.ndarray  # (K, 3) the empty grasps since the last lift or localization
    #                            round, newest first (K = retrieval.max_empty_grasps)
    avoid_valid: np.ndarray    # (K,) bool: the slots of avoid_centres that hold one
    localizations: int       # localization rounds so far
    set_aside: np.ndarray    # (M,) bool: items lifted out and put aside
    done: bool
    success: bool            # the target was lifted (and, with RF, verified)
    aborted: bool            # three consecutive empty grasps (§9.5)

    @property
    def avoid(self) -> tuple[np.ndarray, np.ndarray]:
        """The planner's `avoid` buffer: (centres (K, 3), valid (K,))."""
        return self.avoid_centres, self.avoid_valid

    def forget_failures(self) -> RetrievalState:
        """The state with an empty `avoid` buffer (after a lift or a localization round)."""
        return self.replace(avoid_centres=np.zeros_like(self.avoid_centres),
                            avoid_valid=np.zeros_like(self.avoid_valid))


def episode_metrics(state: RetrievalState) -> dict:
    """Per-episode numbers: picks until success (grasps that lifted an item), every grasp
    attempt, success, retrieval efficiency (§8.3: 1 / picks that lifted an item, 0 on failure),
    abort (§9.5), localization rounds, whether the target was set aside or left the table."""
    return {"picks": state.picks, "attempts": state.attempts, "success": state.success,
            "efficiency": 1.0 / state.picks if state.success else 0.0,
            "aborted": state.aborted, "localizations": state.localizations,
            "target_lost": target_lost(state)}


def target_lost(state: RetrievalState) -> bool:
    """The target is out of reach without success: set aside as a wrong item, or gone from
    the table in a re-settle."""
    return not state.success and bool(state.set_aside[state.target] or not np.asarray(
        state.task.scene.active)[state.target])


class RetrievalEnv:
    """The retrieval loop's physical steps for one static `Config` (module docstring)."""

    def __init__(self, cfg: Config, intrinsics: Intrinsics | None = None):
        """`intrinsics`: the grasp camera's (default: the configured wrist camera's).

        Its readings (re-ranging, read-back, the absence test) follow the Gaussian model of
        `rfusion_jax.rf.sample_range`; `rf.model: channel` is refused here, not half applied."""
        if cfg.rf.model != "gaussian":
            raise ConfigError("rf.model", cfg.rf.model, "the retrieval simulation "
                              "(envs/retrieval.py) ranges with the 'gaussian' model only; the "
                              "channel model drives the search environment")
        self.cfg = cfg
        self.intrinsics = intrinsics or intrinsics_from_config(cfg.camera)
        r = cfg.retrieval
        self._held = jax.jit(lambda scene, grasp: held_object(
            scene, grasp.replace(width=jnp.minimum(grasp.width, cfg.grasp.stroke)),
            r.closing_samples, r.grip_compliance))
        c = cfg.camera
        self._render = jax.jit(lambda scene, key, cam_pos, cam_rot: render_depth(
            scene, cam_pos, cam_rot, self.intrinsics, c.max_range, key, c.noise_coeff,
            c.dropout))

        def verify(key, tag, tag_axis, grasp):
            wrist = self.lifted_wrist(grasp)
            tx, rx, axis = antennas(cfg, wrist, grasp.yaw)
            readings = jax.vmap(lambda k: sample_range(k, tag, tx, rx, tag_axis, axis, cfg.rf))(
                jax.random.split(key, r.verify_readings))
            fingertip = self.lifted_fingertips(grasp)
            index, ok = any_hold_verified(readings, fingertip, tx, rx, r.verify_tolerance)
            return jax.tree.map(lambda x: x[index], readings), ok

        def rerange(key, tag, tag_axis, estimate, yaw, test):
            wrist = estimate + jnp.array([0.0, 0.0, cfg.env.pregrasp_height])
            reading, yaw = range_with_rotation(key, cfg, tag, tag_axis, wrist, yaw)
            tx, rx, _ = antennas(cfg, wrist, yaw)
            return reading, test(reading, estimate, tx, rx, r.relocalize_tolerance)

        def beside(key, tag, tag_axis, estimate, grasp, held_target, turn):
            """A reading from beside the pre-grasp pose, `turn` about z from the direction to
            the workspace centre, holding the item; and that pose's fingertips, tx, rx."""
            k_held, k_pile = jax.random.split(key)
            toward = -estimate[:2] / jnp.maximum(jnp.linalg.norm(estimate[:2]), 1e-6)
            toward = jnp.where(jnp.linalg.norm(estimate[:2]) > 1e-6, toward, jnp.array([1.0, 0]))
            toward = yaw_matrix(turn)[:2, :2] @ toward
            wrist = jnp.clip(estimate + jnp.concatenate([r.absent_offset * toward, jnp.array(
                [cfg.env.pregrasp_height])]), jnp.asarray(cfg.workspace.reach_lower),
                jnp.asarray(cfg.workspace.reach_upper))
            # A held target moves with the gripper and turns with it, so §4.3's rotation
            # cannot change its coupling; a target left in the pile is ranged as usual.
            tx, rx, axis = antennas(cfg, wrist, grasp.yaw)
            held = sample_range(k_held, tag + wrist - self.lifted_wrist(grasp), tx, rx,
                                tag_axis, axis, cfg.rf)
            pile, yaw = range_with_rotation(k_pile, cfg, tag, tag_axis, wrist, grasp.yaw)
            reading = jax.tree.map(lambda a, b: jnp.where(held_target, a, b), held, pile)
            tx, rx, _ = antennas(cfg, wrist, jnp.where(held_target, grasp.yaw, yaw))
            fingertip = fingertips(cfg, wrist, grasp.yaw)
            return reading, fingertip, tx, rx

        def absent(key, tag, tag_axis, estimate, grasp, held_target):
            readings, fingertips, tx, rx = jax.vmap(
                lambda k, turn: beside(k, tag, tag_axis, estimate, grasp, held_target, turn))(
                jax.random.split(key, len(BESIDE_TURNS)), jnp.asarray(BESIDE_TURNS))
            index, held = hold_decided(readings, fingertips, tx, rx, r.verify_tolerance)
            return jax.tree.map(lambda x: x[index], readings), held

        self._verify, self._absent = jax.jit(verify), jax.jit(absent)
        self._rerange = jax.jit(lambda *a: rerange(*a, target_moved))

    def reset(self, task: Task, items: np.ndarray, target: int, estimate, yaw: float = 0.0
              ) -> RetrievalState:
        """The episode after the first localization round, with the gripper empty.

        Args:
          task: the search `Task` (scene and tag); copied to host numpy arrays.
          items: (M,) int LIBRARY index of each slot, -1 unused.
          target: the target's slot.
          estimate: (3,) the first localization round's estimate of the tag (m, world).
          yaw: gripper yaw at the pre-grasp pose (rad).

        Returns:
          A `RetrievalState` with no picks or attempts, one localization round, an empty `avoid`
          buffer of retrieval.max_empty_grasps slots and nothing set aside.
        """
        m = int(np.asarray(task.scene.active).shape[0])
        k = self.cfg.retrieval.max_empty_grasps
        host = jax.tree.map(np.asarray, task)
        return RetrievalState(task=host, items=np.asarray(items, np.int32), target=int(target),
                              estimate=np.asarray(estimate, np.float32), yaw=float(yaw), picks=0,
                              attempts=0, empty_streak=0,
                              avoid_centres=np.zeros((k, 3), np.float32),
                              avoid_valid=np.zeros(k, bool), localizations=1,
                              set_aside=np.zeros(m, bool), done=False, success=False,
                              aborted=False)

    def capture(self, key: jax.Array, state: RetrievalState, cam_pos, cam_rot) -> np.ndarray:
        """The grasp camera's depth image of the scene now (camera noise from config)."""
        return np.asarray(self._render(state.task.scene, key, jnp.asarray(cam_pos),
                                       jnp.asarray(cam_rot)))

    def execute(self, state: RetrievalState, grasp: GraspPose) -> tuple[RetrievalState, int]:
        """Close the fingers at `grasp`; a held item is lifted out of the scene and the rest
        re-settles. Returns the state (grasp counted, not yet verified) and the held slot or
        NO_ITEM. A held target's tag rises with the gripper by `retrieval.lift_height`.

        An empty valid grasp's centre goes to the front of the `avoid` buffer (the oldest
        drops out when it is full); an invalid one tried no place, so adds none. A lift
        empties the buffer: the scene changed under the places that failed."""
        cfg = self.cfg.retrieval
        held = int(self._held(state.task.scene, jax.tree.map(jnp.asarray, grasp)))
        state = state.replace(attempts=state.attempts + 1)
        if held == NO_ITEM:
            streak = state.empty_streak + 1
            aborted = streak >= cfg.max_empty_grasps
            if bool(grasp.valid):
                state = state.replace(
                    avoid_centres=np.concatenate([np.asarray(grasp.centre, np.float32)[None],
                                                  state.avoid_centres[:-1]]),
                    avoid_valid=np.concatenate([[True], state.avoid_valid[:-1]]))
            return state.replace(empty_streak=streak, aborted=aborted,
                                 done=aborted or state.attempts >= cfg.max_picks), held
        scene = state.task.scene
        t = state.target
        pos0, rot0 = np.asarray(scene.pos)[t], np.asarray(scene.rot)[t]
        active = np.asarray(scene.active).copy()
        active[held] = False
        scene = resettle(scene.replace(active=active), state.items, self.cfg, cfg.settle_steps)
        tag, axis = np.asarray(state.task.tag), np.asarray(state.task.tag_axis)
        if held == t:
            tag = tag + np.array([0.0, 0.0, cfg.lift_height])
        else:
            tag, axis = carry_tag(tag, axis, pos0, rot0, np.asarray(scene.pos)[t],
                                  np.asarray(scene.rot)[t])
        task = Task(scene=scene, tag=tag.astype(np.float32), tag_axis=axis.astype(np.float32),
                    material=state.task.material)
        return state.replace(task=task, picks=state.picks + 1, empty_streak=0
                             ).forget_failures(), held

    def lifted_wrist(self, grasp: GraspPose) -> jax.Array:
        """Wrist position holding an item: fingertips at the grasp centre, then lifted by
        `retrieval.lift_height` (the wrist's yaw is the grasp's closing direction)."""
        r = self.cfg.retrieval
        wrist = grasp.centre - yaw_matrix(grasp.yaw) @ jnp.asarray(r.fingertip_offset)
        return wrist + jnp.array([0.0, 0.0, r.lift_height])

    def lifted_fingertips(self, grasp: GraspPose) -> jax.Array:
        """The fingertips at `lifted_wrist`: the grasp centre lifted by `retrieval.lift_height`
        (`envs.search.fingertips` of the lifted wrist)."""
        return grasp.centre + jnp.array([0.0, 0.0, self.cfg.retrieval.lift_height])

    def verify(self, key: jax.Array, state: RetrievalState, grasp: GraspPose
               ) -> tuple[RangeReading, bool]:
        """`retrieval.verify_readings` readings of the target's tag from the lifted wrist: the
        one that decided, and whether one says the target is in the gripper (§5 Grasping
        Verification, `rfusion_jax.verify.any_hold_verified`)."""
        reading, ok = self._verify(key, state.task.tag, state.task.tag_axis,
                                   jax.tree.map(jnp.asarray, grasp))
        return jax.tree.map(np.asarray, reading), bool(ok)

    def check_hold(self, key: jax.Array, state: RetrievalState, grasp: GraspPose, held: int
                   ) -> tuple[RangeReading, bool, RangeReading | None]:
        """(lifted reading, held, beside reading or None): is `state`'s target in the gripper,
        which holds slot `held` (§5)? `verify`, then `absent` where the lifted tag is unread."""
        reading, verified = self.verify(key, state, grasp)
        if reading.valid:
            return reading, verified, None
        _, k_absent = jax.random.split(key)
        beside, verified = self.absent(k_absent, state, grasp, held)
        return reading, verified, beside

    def rerange(self, key: jax.Array, state: RetrievalState) -> tuple[RangeReading, bool]:
        """A reading from the pre-grasp pose before a retry (rotating while it is invalid,
        §4.3), and whether it says the target moved away from the estimate (§5 Recovering
        from Errors)."""
        reading, moved = self._rerange(key, state.task.tag, state.task.tag_axis,
                                       state.estimate, jnp.float32(state.yaw))
        return jax.tree.map(np.asarray, reading), bool(moved)

    def absent(self, key: jax.Array, state: RetrievalState, grasp: GraspPose, held: int
               ) -> tuple[RangeReading, bool]:
        """The hold check when the held tag is unreadable (§5): readings from beside the
        pre-grasp pose (`retrieval.absent_offset` towards the workspace centre, where a dipole
        unreadable from straight above reads, then a quarter turn about the estimate,
        `BESIDE_TURNS`), rotating while invalid, with the gripper still holding slot `held`;
        the reading that decided and whether the target is held
        (`rfusion_jax.verify.hold_decided`)."""
        reading, held = self._absent(key, state.task.tag, state.task.tag_axis, state.estimate,
                                     jax.tree.map(jnp.asarray, grasp), held == state.target)
        return jax.tree.map(np.asarray, reading), bool(held)


# --- The loops ---------------------------------------------------------------------------------

Localize = Callable[[jax.Array, Task], np.ndarray]           # (key, task) -> estimate (3,)
View = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # estimate -> (cam_pos, cam_rot)
Plan = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                 tuple[np.ndarray, np.ndarray]], GraspPose]
#          (depth, cam_pos, cam_rot, estimate, avoid) -> grasp; avoid: (centres (K, 3),
#          valid (K,)) of grasps that just lifted nothing, to grasp elsewhere than
#          (`agents.grasping.planner.plan_grasp`'s avoid)


def grasp_once(env: RetrievalEnv, key: jax.Array, state: RetrievalState, view: View,
               plan: Plan, aim: np.ndarray) -> tuple[RetrievalState, int, GraspPose, dict]:
    """Move above `aim` in x-y, capture depth, plan a grasp there away from the grasps that
    just failed (`state.avoid`) and execute it.

    Args:
      env: the retrieval environment.
      key: PRNG key of the depth image's noise (`RetrievalEnv.capture`).
      state: the episode before the grasp.
      view: aim -> (cam_pos (3,), cam_rot (3, 3)), the grasping view's camera pose.
      plan: (depth, cam_pos, cam_rot, aim, avoid) -> `GraspPose`.
      aim: (3,) the point to grasp at (m, world): the estimate, or the baseline's item top.

    Returns:
      (state, held, grasp, seen): the state after `RetrievalEnv.execute`, the held slot or
      NO_ITEM, the planned `GraspPose` (numpy) and {"depth": (H, W) m, "cam_pos", "cam_rot"}.
    """
    cam_pos, cam_rot = (np.asarray(a) for a in view(aim))
    depth = env.capture(key, state, cam_pos, cam_rot)
    grasp = jax.tree.map(np.asarray, plan(depth, cam_pos, cam_rot, aim, state.avoid))
    state, held = env.execute(state, grasp)
    return state, held, grasp, {"depth": depth, "cam_pos": cam_pos, "cam_rot": cam_rot}


def nothing_to_grasp(grasp: GraspPose) -> bool:
    """The planner returned no grasp (`GraspPose.valid` False): nothing it can hold lies in
    the attention mask about the estimate, so the same estimate plans the same nothing again;
    like a moved target (§5 Recovering from Errors), this calls for another localization round.
    An estimate off the pile (the table bare under it) or one whose re-range reads nothing (a
    tag unreadable from above the estimate gives no evidence of a move) is caught only so."""
    return not bool(np.asarray(grasp.valid))


def run_retrieval(env: RetrievalEnv, key: jax.Array, state: RetrievalState,
                  localize: Localize | None, view: View, plan: Plan
                  ) -> tuple[RetrievalState, list[dict]]:
    """The §5 loop from a localized state until success, abort or `max_picks` grasps.

    Each round: grasp at the estimate; a lifted item is ranged (verification): the target ends
    the episode, a wrong item is set aside. Before the next grasp the robot ranges from the
    pre-grasp pose and, unless `localize` is None (§8.3 keeps its injected estimate), calls
    `localize` on the scene as it is now when the target moved or the planner found nothing it
    could grasp at the estimate (`nothing_to_grasp`; at most `retrieval.max_localizations`
    rounds in all), which also clears the failed grasps the planner avoids. Returns the final
    state and one event dict per step (for printing and drawing).

    Args:
      env: the retrieval environment.
      key: PRNG key, split every round for the view, verification, re-ranging and localization.
      state: the localized episode (`RetrievalEnv.reset`).
      localize: (key, task) -> (3,) estimate (m), a new localization round; None: never.
      view: estimate -> (cam_pos (3,), cam_rot (3, 3)), the grasping view's camera pose.
      plan: (depth, cam_pos, cam_rot, estimate, avoid) -> `GraspPose`.

    Returns:
      (state, events): the finished `RetrievalState` and a list of dicts whose "kind" is
      "grasp", "rerange" or "localize".
    """
    cfg = env.cfg.retrieval
    events = []
    while not state.done:
        key, k_view, k_verify, k_range, k_loc = jax.random.split(key, 5)
        state, held, grasp, seen = grasp_once(env, k_view, state, view, plan, state.estimate)
        event = {"kind": "grasp", "grasp": grasp, "held": held, "estimate": state.estimate,
                 "scene": state.task.scene, **seen}
        if held != NO_ITEM:
            reading, verified, beside = env.check_hold(k_verify, state, grasp, held)
            if beside is not None:  # the held tag was unreadable: is the target still there?
                event["absent_reading"] = beside
            event.update(reading=reading, verified=verified, is_target=held == state.target)
            if verified:
                state = state.replace(done=True, success=held == state.target)
            else:
                aside = state.set_aside.copy()
                aside[held] = True
                state = state.replace(set_aside=aside, done=held == state.target or (
                    state.attempts >= cfg.max_picks))
        events.append(event)
        state = state.replace(done=state.done or target_lost(state))
        if state.done:
            break
        reading, moved = env.rerange(k_range, state)
        events.append({"kind": "rerange", "reading": reading, "moved": moved,
                       "estimate": state.estimate})
        if (moved or nothing_to_grasp(grasp)) and localize is not None and (
                state.localizations < cfg.max_localizations):
            estimate = np.asarray(localize(k_loc, jax.tree.map(jnp.asarray, state.task)))
            state = state.replace(estimate=estimate.astype(np.float32),
                                  localizations=state.localizations + 1).forget_failures()
            events.append({"kind": "localize", "estimate": state.estimate})
    return state, events


def piles(scene: Scene, items: np.ndarray, gap: float = 0.01) -> np.ndarray:
    """(M,) int32 pile label of each active slot (-1 inactive): items whose bounding circles
    in x-y come within `gap` of each other share a pile (connected components)."""
    active = np.flatnonzero(np.asarray(scene.active))
    label = np.full(len(items), -1, np.int32)
    xy = np.asarray(scene.pos, float)[:, :2]
    r = np.array([LIBRARY[int(k)].rbound if k >= 0 else 0.0 for k in items])
    parent = {int(j): int(j) for j in active}

    def root(j):
        while parent[j] != j:
            parent[j] = parent[parent[j]]
            j = parent[j]
        return j

    for a in active:
        for b in active:
            if a < b and np.linalg.norm(xy[a] - xy[b]) <= r[a] + r[b] + gap:
                parent[root(int(a))] = root(int(b))
    roots = sorted({root(int(j)) for j in active})
    for j in active:
        label[j] = roots.index(root(int(j)))
    return label


def top_of_largest_pile(scene: Scene, items: np.ndarray) -> int:
    """The slot whose top is highest in the pile with the most items (ties: the first)."""
    label = piles(scene, items)
    counts = np.bincount(label[label >= 0])
    members = np.flatnonzero(label == int(np.argmax(counts)))
    tops = [top_height(int(scene.geom_type[j]), np.asarray(scene.size[j], float),
                 np.asarray(scene.pos[j], float), np.asarray(scene.rot[j], float))
            for j in members]
    return int(members[int(np.argmax(tops))])


def target_visible(scene: Scene, target: int, cfg: Config, seed: int = 0) -> bool:
    """A camera straight above the target, at the top of the reach box, sees at least
    `scenes.los_visible` of the target's interior points (the LOS test of envs/scenes/)."""
    p = np.asarray(scene.pos)[target]
    above = np.array([[p[0], p[1], cfg.workspace.reach_upper[2]]], np.float32)
    seen = target_visibility(scene, target, above, np.random.default_rng(seed), cfg)
    return float(seen.mean()) >= cfg.scenes.los_visible


def run_mechanical_search(env: RetrievalEnv, key: jax.Array, state: RetrievalState,
                          view: View, plan: Plan) -> tuple[RetrievalState, list[dict]]:
    """The vision-only baseline (§9.3, [5]): no RF. While the target is hidden, grasp the top
    item of the largest pile (aiming at its top) and set it aside; once it is visible, grasp
    the target itself. Success is lifting the target (seen, not ranged); the abort rule and
    the pick cap are the loop's (§9.5).

    Args:
      env: the retrieval environment.
      key: PRNG key, split every round for the view.
      state: the episode (`RetrievalEnv.reset`; its estimate is not used).
      view: aim -> (cam_pos (3,), cam_rot (3, 3)), the grasping view's camera pose.
      plan: (depth, cam_pos, cam_rot, aim, avoid) -> `GraspPose`.

    Returns:
      (state, events): the finished `RetrievalState` and one "grasp" event dict per grasp
      (with "visible": whether the target was visible before it).
    """
    cfg = env.cfg.retrieval
    events = []
    while not state.done:
        key, k_view = jax.random.split(key)
        scene = state.task.scene
        t = state.target
        visible = target_visible(scene, t, env.cfg)
        slot = t if visible else top_of_largest_pile(scene, state.items)
        aim = np.asarray(scene.pos)[slot].copy()
        aim[2] = top_height(int(scene.geom_type[slot]), np.asarray(scene.size[slot], float),
                      np.asarray(scene.pos[slot], float), np.asarray(scene.rot[slot], float))
        state, held, grasp, seen = grasp_once(env, k_view, state, view, plan, aim)
        events.append({"kind": "grasp", "grasp": grasp, "held": held, "estimate": aim,
                       "scene": state.task.scene, "visible": visible, **seen})
        if held == t:
            state = state.replace(done=True, success=True)
        elif held != NO_ITEM:
            aside = state.set_aside.copy()
            aside[held] = True
            state = state.replace(set_aside=aside, done=state.attempts >= cfg.max_picks)
        state = state.replace(done=state.done or target_lost(state))
    return state, events
