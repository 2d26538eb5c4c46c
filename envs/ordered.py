"""Ordered multi-item retrieval (§2: "a specific item (or an ordered list of items)"): the tagged
items of a list retrieved one after the other from one scene, in the list's order, each by the
§5 loop of envs/retrieval.py, re-using what the robot learnt on the way.

    oenv = OrderedEnv(retrieval_env, search_env)
    items, events = run_ordered(oenv, key, task, slots, tags, tag_axes, targets, search,
                                view, plan)

What is carried from one item to the next (`Memory`; `reuse=False` carries nothing, every
round starting from a random pose with nothing carved or read: the from-scratch comparison):
- The table plane and the carved cloud of the last localization round. After every lift the
  cloud is restored (possible again) in the columns within `retrieval.resettle_radius` (x-y) of
  the grasp, where the pile may have re-settled into space once seen free, and carved again by
  the wrist camera's view from the pre-grasp pose: the retrieved item's voxels, seen empty from
  there, become free space, and whatever fell into them stays possible (`OrderedEnv.refresh`).
- The readings of every later item's tag. The reader inventories every tag of the list at each
  vantage point (`OrderedEnv.inventory`), so the round that localizes item k also ranges items
  k+1..N. Before item k's first grasp the robot ranges each later tag from the pre-grasp pose
  (rotating while invalid, §4.3); once item k is out it ranges them again from the same pose
  and yaw; a tag whose round trip changed (`rfusion_jax.verify.reading_changed`) loses its
  readings. Item k+1's round then starts where the robot is (above item k) from its tag's
  newest `retrieval.carry_readings` valid readings (`envs.search.SearchEnv.resume`).
- Set-aside items stay out of the workspace (inactive). A later item of the list lifted while
  an earlier one is retrieved is recognised by ranging its tag in the gripper
  (`RetrievalEnv.check_hold`, the target's own check: from beside the pile when the tag does
  not read in the gripper) and put aside where the robot knows it: its turn costs one pick and
  no search. One not recognised is lost (its item fails).

Re-localizations inside one item's loop start from scratch, as in `run_retrieval`. The
simulator carries every tag of the list with its body through each re-settle (`carry_tag`);
`run_ordered` reports, per item, how many carried tags had truly moved more than `MOVED` while
the range check kept their readings.

Layering: `rfusion_jax` and `envs` only; the search policy comes in as a callable.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.retrieval import NO_ITEM, Plan, RetrievalEnv, View, carry_tag, run_retrieval
from envs.search import SearchEnv, SearchState, Task, antennas, camera_pose, range_with_rotation
from rfusion_jax.cloud import carve, voxel_centres
from rfusion_jax.rf import sample_range
from rfusion_jax.types import RangeReading, pytree_dataclass
from rfusion_jax.verify import reading_changed

MOVED = 0.01  # m: a carried tag displaced further than this counts as truly moved (diagnostic)
_NO_READINGS = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))  # tx, rx, round_trip of none

# (key, task, prior) -> the final SearchState of one localization round; prior None: from a
# random start (`SearchEnv.reset`), else `SearchEnv.resume(prior)`.
Search = Callable[[jax.Array, Task, SearchState | None], SearchState]


@pytree_dataclass
class Memory:
    """What the robot knows between items (host-side numpy)."""

    plane: np.ndarray      # (4,) the table plane of the first view
    possible: np.ndarray   # (V,) bool: the carved cloud
    readings: dict         # list position -> (tx (n, 3), rx (n, 3), round_trip (n,)): valid
    #                        readings of that item's tag, oldest first


class OrderedEnv:
    """The jitted pieces of `run_ordered` for one retrieval and one search environment."""

    def __init__(self, renv: RetrievalEnv, senv: SearchEnv):
        self.renv, self.senv = renv, senv
        cfg = senv.cfg

        def inventory(key, s, start, tags, axes):
            """Readings of tags (P, 3) at the round's vantage points [start, s.t)."""
            t_max = s.valid.shape[0]
            ant = jax.vmap(lambda w, y: antennas(cfg, w, y)[2])(s.wrists, s.yaws)

            def one(k, tag, axis):
                return jax.vmap(lambda kk, tx, rx, a: sample_range(kk, tag, tx, rx, axis, a,
                                                                  cfg.rf))(
                    jax.random.split(k, t_max), s.tx, s.rx, ant)
            r = jax.vmap(one)(jax.random.split(key, tags.shape[0]), tags, axes)
            slots = jnp.arange(t_max)
            return r.round_trip, r.valid & (slots >= start) & (slots < s.t)

        def reference(key, tags, axes, wrist, yaw):
            """Each tag (P, 3) ranged from `wrist`, rotating while invalid: (reading, yaw)."""
            return jax.vmap(lambda k, t, a: range_with_rotation(k, cfg, t, a, wrist, yaw))(
                jax.random.split(key, tags.shape[0]), tags, axes)

        def changed(key, before, yaws, tags, axes, wrist):
            """Each tag ranged again at the yaw of its `before` reading: may it have moved?"""
            def one(k, b, y, t, a):
                tx, rx, ant = antennas(cfg, wrist, y)
                return reading_changed(b, sample_range(k, t, tx, rx, a, ant, cfg.rf),
                                       cfg.retrieval.relocalize_tolerance)
            return jax.vmap(one)(jax.random.split(key, tags.shape[0]), before, yaws, tags, axes)

        def refresh(key, possible, plane, scene, lifts, lifted, wrist, yaw):
            """The cloud restored around the lifts (K, 2) x-y where `lifted`, then carved by
            the wrist camera's view from `wrist`, `yaw`."""
            xy = voxel_centres(senv.grid)[:, :2]
            near = jnp.linalg.norm(xy[:, None] - lifts[None], axis=-1) <= (
                cfg.retrieval.resettle_radius)
            possible = possible | jnp.any(near & lifted[None], axis=1)
            depth = senv.render_view(key, scene, wrist, yaw)
            cam_pos, cam_rot = camera_pose(cfg, wrist, yaw)
            return carve(senv.grid, possible, depth, senv.intrinsics, cam_pos, cam_rot, plane)

        self._inventory, self._reference = jax.jit(inventory), jax.jit(reference)
        self._changed, self._refresh = jax.jit(changed), jax.jit(refresh)

    def inventory(self, key, s: SearchState, start: int, tags, axes):
        """(round_trip (P, T), valid (P, T)): the other tags (P, 3) read at the vantage points
        [start, s.t) of a finished round, from its antennas (the reader sees every EPC)."""
        rt, ok = self._inventory(key, s, jnp.int32(start), jnp.asarray(tags, jnp.float32),
                                 jnp.asarray(axes, jnp.float32))
        return np.asarray(rt), np.asarray(ok)

    def reference(self, key, tags, axes, wrist, yaw) -> tuple[RangeReading, np.ndarray]:
        """Each tag ranged from the pre-grasp pose (rotating while invalid): readings, yaws."""
        r, yaws = self._reference(key, jnp.asarray(tags, jnp.float32),
                                  jnp.asarray(axes, jnp.float32), jnp.asarray(wrist),
                                  jnp.float32(yaw))
        return r, np.asarray(yaws)

    def changed(self, key, before, yaws, tags, axes, wrist) -> np.ndarray:
        """(P,) bool: `reading_changed` of each tag ranged again at its reference yaw."""
        return np.asarray(self._changed(key, before, jnp.asarray(yaws),
                                        jnp.asarray(tags, jnp.float32),
                                        jnp.asarray(axes, jnp.float32), jnp.asarray(wrist)))

    def refresh(self, key, memory: Memory, scene, lifts: list, wrist, yaw) -> Memory:
        """`memory` with its cloud restored around the grasps that lifted an item (x-y of
        each, at most retrieval.max_picks) and carved by a view from the pre-grasp pose."""
        k = self.renv.cfg.retrieval.max_picks
        xy = np.zeros((k, 2), np.float32)
        xy[:len(lifts)] = np.asarray(lifts, np.float32).reshape(-1, 2)[:k]
        possible = self._refresh(key, jnp.asarray(memory.possible), jnp.asarray(memory.plane),
                                 jax.tree.map(jnp.asarray, scene), jnp.asarray(xy),
                                 jnp.arange(k) < len(lifts), jnp.asarray(wrist),
                                 jnp.float32(yaw))
        return memory.replace(possible=np.asarray(possible))

    def prior(self, memory: Memory, position: int, wrist, yaw) -> SearchState:
        """The `SearchEnv.resume` prior of item `position`: the memory's plane and cloud and
        the newest retrieval.carry_readings valid readings of its tag (at most
        env.max_vantage_points - localize.stop_consecutive, so that the stopping rule can
        fire on new ones), at `wrist`, `yaw`."""
        senv = self.senv
        t_max = senv.cfg.env.max_vantage_points
        carry = min(self.renv.cfg.retrieval.carry_readings,   # room for the stopping rule
                    t_max - senv.cfg.localize.stop_consecutive)
        tx, rx, rt = (a[-carry:] if carry else a[:0] for a in memory.readings.get(
            position, _NO_READINGS))
        n = len(rt)
        pad = lambda a, shape: np.concatenate([a, np.zeros((t_max - n, *shape))]).astype(
            np.float32)  # noqa: E731
        s = senv.blank_state(None, jnp.asarray(wrist, jnp.float32), jnp.float32(yaw))
        return s.replace(t=jnp.int32(n), plane=jnp.asarray(memory.plane),
                         possible=jnp.asarray(memory.possible), tx=jnp.asarray(pad(tx, (3,))),
                         rx=jnp.asarray(pad(rx, (3,))), round_trip=jnp.asarray(pad(rt, ())),
                         valid=jnp.arange(t_max) < n)


def _add_readings(memory: Memory, positions, s: SearchState, round_trip, valid) -> Memory:
    """`memory` with the inventory (P, T) of the items at `positions` appended."""
    readings = dict(memory.readings)
    tx, rx = np.asarray(s.tx), np.asarray(s.rx)
    for p, rt, ok in zip(positions, round_trip, valid):
        old = readings.get(p, _NO_READINGS)
        readings[p] = (np.concatenate([old[0], tx[ok]]), np.concatenate([old[1], rx[ok]]),
                       np.concatenate([old[2], rt[ok]]))
    return memory.replace(readings=readings)


def run_ordered(oenv: OrderedEnv, key: jax.Array, task: Task, slots: np.ndarray,
                tags: np.ndarray, tag_axes: np.ndarray, targets, search: Search, view: View,
                plan: Plan, reuse: bool = True) -> tuple[list[dict], list[list[dict]]]:
    """Retrieve the items in slots `targets` of `task.scene` in that order (module docstring).

    Args:
      oenv: the `OrderedEnv`.
      key: PRNG key, split once per item (its rounds, inventories, range checks, the loop).
      task: the scene (its tag unused).
      slots: (M,) int LIBRARY index of each slot, -1 unused.
      tags: (M, 3) every slot's tag position (m, world; `Bank.tag_pos` of the scene).
      tag_axes: (M, 3) every slot's tag dipole axis.
      targets: the slots to retrieve, in order (distinct, active).
      search: (key, task, prior or None) -> final `SearchState` of a localization round.
      view: aim -> (cam_pos, cam_rot), the grasping view.
      plan: the grasp planner (`envs.retrieval.Plan`).
      reuse: carry the cloud and the readings between items; False: every round from scratch.

    Returns:
      (items, events): per item in order a dict of "slot", "success", "picks", "attempts",
      "travel" (m, its localization rounds: vantage points and the move to the pre-grasp
      pose), "vantage_points" (new readings of its first round), "carried" (readings it
      started from), "localizations", "set_aside_known" (it was already put aside),
      "missed_moves" (carried tags that truly moved more than MOVED with their readings
      kept); and each item's `run_retrieval` events.
    """
    renv, senv = oenv.renv, oenv.senv
    cfg = renv.cfg
    targets = [int(t) for t in targets]
    scene = jax.tree.map(np.asarray, task.scene)
    tags, tag_axes = np.array(tags, np.float32), np.array(tag_axes, np.float32)
    memory, wrist, yaw, known = None, None, 0.0, set()
    out, all_events = [], []
    for k, t in enumerate(targets):
        key, k_loc, k_inv, k_ref, k_ret, k_chk, k_view, k_id = jax.random.split(key, 8)
        row = {"slot": t, "success": False, "picks": 0, "attempts": 0, "travel": 0.0,
               "vantage_points": 0, "carried": 0, "localizations": 0,
               "set_aside_known": t in known, "missed_moves": 0}
        if t in known:  # recognised earlier and put aside: picked from where it lies
            out.append({**row, "success": True, "picks": 1, "attempts": 1})
            all_events.append([])
            continue
        if not scene.active[t]:  # lost: set aside unrecognised, or off the table
            out.append(row)
            all_events.append([])
            continue
        task_k = Task(scene=scene, tag=tags[t], tag_axis=tag_axes[t])
        prior = (oenv.prior(memory, k, wrist, yaw) if reuse and memory is not None else None)
        s = jax.tree.map(np.asarray, search(k_loc, jax.tree.map(jnp.asarray, task_k), prior))
        carried = 0 if prior is None else int(prior.t)
        travels = [float(senv.info(jax.tree.map(jnp.asarray, s))["travelled"])]
        later = [p for p in range(k + 1, len(targets)) if targets[p] not in known
                 and scene.active[targets[p]]]
        later_slots = [targets[p] for p in later]
        pregrasp = np.asarray(senv.clip_to_reach(jnp.asarray(
            s.estimate + np.array([0.0, 0.0, cfg.env.pregrasp_height], np.float32))))
        if reuse:
            memory = Memory(plane=s.plane, possible=s.possible, readings=(
                {} if memory is None else {p: r for p, r in memory.readings.items()
                                           if p in later}))
            if later:
                rt, ok = oenv.inventory(k_inv, s, carried, tags[later_slots],
                                        tag_axes[later_slots])
                memory = _add_readings(memory, later, s, rt, ok)
                before, ref_yaws = oenv.reference(k_ref, tags[later_slots],
                                                  tag_axes[later_slots], pregrasp, s.yaw)
        start_pos, start_rot = scene.pos.copy(), scene.rot.copy()
        start_tags = {j: (tags[j].copy(), tag_axes[j].copy()) for j in later_slots}

        def localize(kk, tt):
            again = jax.tree.map(np.asarray, search(kk, tt, None))
            travels.append(float(senv.info(jax.tree.map(jnp.asarray, again))["travelled"]))
            return again.estimate

        rstate = renv.reset(task_k, slots, t, s.estimate, float(s.yaw))
        rstate, events = run_retrieval(renv, k_ret, rstate, localize, view, plan)
        scene = rstate.task.scene
        for j, (tag0, axis0) in start_tags.items():  # the simulator moves each tag with its body
            tags[j], tag_axes[j] = carry_tag(tag0, axis0, start_pos[j], start_rot[j],
                                             scene.pos[j], scene.rot[j])
        lifts = [e for e in events if e["kind"] == "grasp" and e["held"] != NO_ITEM]
        for e in lifts:  # a later item in the gripper: the target's own hold check, for it
            j = int(e["held"])
            if j in start_tags:
                k_id, k_one = jax.random.split(k_id)
                held = rstate.replace(target=j, task=Task(scene=scene, tag=tags[j] + np.array(
                    [0.0, 0.0, cfg.retrieval.lift_height], np.float32), tag_axis=tag_axes[j]))
                if renv.check_hold(k_one, held, e["grasp"], j)[1]:
                    known.add(j)
        if reuse and later:
            still = [i for i, j in enumerate(later_slots) if scene.active[j] and j not in known]
            moved = oenv.changed(k_chk, before, ref_yaws, tags[later_slots],
                                 tag_axes[later_slots], pregrasp)
            shift = {j: float(np.linalg.norm(tags[j] - start_tags[j][0])) for j in later_slots}
            row["missed_moves"] = sum(1 for i in still if not moved[i]
                                      and shift[later_slots[i]] > MOVED)
            keep = {later[i] for i in still if not moved[i]}
            memory = memory.replace(readings={p: r for p, r in memory.readings.items()
                                              if p in keep})
            memory = oenv.refresh(k_view, memory, scene,
                                  [np.asarray(e["grasp"].centre)[:2] for e in lifts], pregrasp,
                                  rstate.yaw)
        wrist, yaw = pregrasp, float(rstate.yaw)
        out.append({**row, "success": bool(rstate.success), "picks": rstate.picks,
                    "attempts": rstate.attempts, "travel": float(sum(travels)),
                    "vantage_points": int(s.t) - carried, "carried": carried,
                    "localizations": rstate.localizations})
        all_events.append(events)
    return out, all_events
