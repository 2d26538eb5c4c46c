"""The vectorized RF-visual search environment (§4, §6.2), gymnax-style and pure.

    env = SearchEnv(config)
    state, obs = env.reset(key, task)
    state, obs, reward, done, info = env.step(key, state, action)

Both are written for one environment and are jittable once and vmappable over thousands.

A step moves the wrist in a straight line to a point of the 75-point action grid (§4.2, fn. 6),
clipped to the reach box; takes a reading, rotating the gripper in place while polarization
mismatch keeps the SNR below threshold (§4.3: an automatic part of a reading rather than extra
actions, so that the action space stays the paper's 75 and a rotation, which costs no travel,
is never a choice the agent can waste steps on); renders the wrist camera's depth image; carves
the dense cloud with that view (§3 Step 2); adds the new reading's shell to the candidate mask
(Eq. 2); clusters a fixed-size sample of the candidates (fn. 2); trilaterates (§4.3) from the
previous estimate and the candidates' centre, inside the candidates' box; builds the observation
(RF-DOP Eq. 3-5, visual extent, displacement Eq. 6, plus a few justified extras, see
`observation`); and tests the (4 cm, 2×) stopping rule (§8.2). An episode ends when the rule
fires or the vantage-point slots run out; it is then paid `episode_reward` (§4.2) with the
travel to the pre-grasp pose above the estimate included (docs/architecture.md §3).

Only the newest view and reading are fused at each step: carving and Eq. 2 are both monotone
(a voxel once carved or once inconsistent with a reading stays so), so the state keeps the
carved mask and a per-voxel count of violated readings, and a step costs O(V) rather than
O(V · readings). k-means runs on `fusion.cluster_sample` candidates drawn by stratified
sampling rather than on every voxel.

Besides `SearchEnv` (with `Task` and `SearchState`): the wrist geometry `yaw_matrix`, `antennas`,
`fingertips` and `camera_pose`, `action_grid`, `range_with_rotation`, `stratified_sample`, and
`auto_reset` (with `resets_per_step`) for training.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from rfusion_jax.camera import deproject, intrinsics_from_config, render_depth, top_down_rotation
from rfusion_jax.channel import sample_reading
from rfusion_jax.cloud import (
    TABLE_PRIOR,
    carve,
    fit_table_plane,
    masked_box,
    voxel_centres,
    voxel_grid_from_config,
)
from rfusion_jax.config import Config
from rfusion_jax.features import displacement, rf_dop
from rfusion_jax.fusion import add_reading, masked_kmeans, reading_tolerance
from rfusion_jax.localize import best_estimate, should_stop, trilaterate
from rfusion_jax.reward import episode_reward
from rfusion_jax.rf import safe_norm
from rfusion_jax.tof import crlb_position, crlb_round_trip, hop_frequencies
from rfusion_jax.types import RangeReading, Scene, pytree_dataclass

OBS_SIZE = 16


@pytree_dataclass
class Task:
    """One search problem: the scene and the tag on its target (§6.2)."""

    scene: Scene
    tag: jax.Array       # (3,) tag position (m)
    tag_axis: jax.Array  # (3,) unit dipole axis
    material: jax.Array | None = None  # (M, 2) (n, α Np/m) per slot, for rf.model: channel
    #                                    (envs.scenes.library.slot_materials)


@pytree_dataclass
class SearchState:
    """Everything one environment carries between steps (fixed shapes).

    `task` is the simulator's truth (the scene to render, the tag to range); every other field
    is the belief built from the views and readings. `update`, `observation` and `is_done` read
    only the belief, so the robot, which has no truth, runs them on a state whose task is
    None."""

    task: Task | None
    wrist: jax.Array         # (3,) current vantage point
    yaw: jax.Array           # () gripper yaw
    t: jax.Array             # () int32: vantage points taken
    done: jax.Array          # () bool
    travelled: jax.Array     # () m along the vantage points so far
    wrists: jax.Array        # (T, 3) wrist position of each vantage point
    yaws: jax.Array          # (T,) gripper yaw of each reading
    tx: jax.Array            # (T, 3) antennas of each reading
    rx: jax.Array            # (T, 3)
    round_trip: jax.Array    # (T,) 0 where invalid
    snr_db: jax.Array        # (T,) dB: each reading's SNR (`RangeReading.snr_db`), 0 unread
    valid: jax.Array         # (T,) bool
    plane: jax.Array         # (4,) table plane fitted on the first view
    possible: jax.Array      # (V,) bool: the carved dense cloud
    violations: jax.Array    # (V,) uint8: valid readings each voxel violates (Eq. 2)
    centres: jax.Array       # (k, 3) cluster centres C
    centre_valid: jax.Array  # (k,) bool
    estimate: jax.Array      # (3,) latest position estimate
    estimate_ok: jax.Array   # () bool
    history: jax.Array       # (S, 3) newest-last estimates for the stopping rule
    history_ok: jax.Array    # (S,) bool


def yaw_matrix(yaw: jax.Array) -> jax.Array:
    """Rotation about world z by `yaw` (the gripper looks straight down)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])


def antennas(cfg: Config, wrist: jax.Array, yaw: jax.Array):
    """World (tx, rx, polarization axis) for a wrist position and yaw (hand-eye offsets)."""
    rot = yaw_matrix(yaw)
    return (wrist + rot @ jnp.asarray(cfg.wrist.tx_offset),
            wrist + rot @ jnp.asarray(cfg.wrist.rx_offset),
            rot @ jnp.asarray(cfg.wrist.antenna_axis))


def fingertips(cfg: Config, wrist: jax.Array, yaw: jax.Array) -> jax.Array:
    """World position of the fingertips' centre for a wrist position and yaw
    (`retrieval.fingertip_offset` in the wrist frame)."""
    return wrist + yaw_matrix(yaw) @ jnp.asarray(cfg.retrieval.fingertip_offset)


def camera_pose(cfg: Config, wrist: jax.Array, yaw: jax.Array):
    """World position and world-from-optical rotation of the wrist camera (looking down)."""
    return wrist + yaw_matrix(yaw) @ jnp.asarray(cfg.wrist.camera_offset), top_down_rotation(yaw)


def action_grid(cfg: Config) -> jax.Array:
    """(A, 3) wrist displacements of the action grid centred at the wrist (§4.2, fn. 6)."""
    axes = [jnp.linspace(-g / 2, g / 2, n)
            for g, n in zip(cfg.env.action_grid, cfg.env.grid_shape)]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def range_with_rotation(key: jax.Array, cfg: Config, tag: jax.Array, tag_axis: jax.Array,
                        wrist: jax.Array, yaw: jax.Array, scene: Scene | None = None,
                        material: jax.Array | None = None) -> tuple[RangeReading, jax.Array]:
    """A reading at `wrist`, rotating by `rotation_step_deg` while it is invalid (§4.3).

    Returns the first valid reading (the last try if none is) and the yaw it was taken at.

    Args:
      key: PRNG key, split over the env.max_rotations + 1 tries.
      cfg: the whole config (env.max_rotations, env.rotation_step_deg, wrist offsets, rf).
      tag: (3,) tag position (m, world; `Task.tag`).
      tag_axis: (3,) the tag's dipole axis (`Task.tag_axis`).
      wrist: (3,) wrist position (m, world).
      yaw: () gripper yaw of the first try (rad).
      scene, material: the scene and its per-slot (n, α) (`Task.material`), which the
        channel model (`rf.model: channel`, `rfusion_jax.channel.sample_reading`) needs.

    Returns:
      (reading, yaw): the chosen `RangeReading` of () fields and the () yaw (rad) it was
      taken at.
    """
    tries = cfg.env.max_rotations + 1
    yaws = yaw + jnp.deg2rad(cfg.env.rotation_step_deg) * jnp.arange(tries)

    def one(k, y):
        tx, rx, axis = antennas(cfg, wrist, y)
        return sample_reading(k, tag, tx, rx, tag_axis, axis, scene, material, cfg.rf,
                              cfg.channel)

    readings = jax.vmap(one)(jax.random.split(key, tries), yaws)
    pick = jnp.where(jnp.any(readings.valid), jnp.argmax(readings.valid), tries - 1)
    return jax.tree.map(lambda x: x[pick], readings), yaws[pick]


def stratified_sample(key: jax.Array, mask: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """`size` indices drawn evenly over the True entries of `mask`, and whether any exist.

    Stratified: the i-th draw is the ⌊(i + u_i) / size · n⌋-th True entry, so every part of the
    candidate region is represented even when it holds thousands of voxels.
    """
    counts = jnp.cumsum(mask.astype(jnp.int32))
    n = counts[-1]
    u = (jnp.arange(size) + jax.random.uniform(key, (size,))) / size
    rank = jnp.minimum(jnp.floor(u * n).astype(jnp.int32), jnp.maximum(n - 1, 0))
    return jnp.searchsorted(counts, rank, side="right"), n > 0


class SearchEnv:
    """The search environment for one static `Config` (see the module docstring)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.grid = voxel_grid_from_config(cfg.workspace, cfg.fusion)
        self.intrinsics = intrinsics_from_config(cfg.camera)
        self.actions = action_grid(cfg)
        self.num_actions = int(self.actions.shape[0])
        self.tolerance = reading_tolerance(cfg.rf.delta, cfg.fusion.voxel_size)

    # Equal configs, equal environments: `_measure`'s jit takes the environment as a static
    # argument, so one trace of a vantage point per config serves every program built on it.
    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other.cfg == self.cfg

    def __hash__(self) -> int:
        return hash(self.cfg)

    # --- pieces of a step, each for one environment -------------------------------------------

    def candidates(self, s: SearchState) -> jax.Array:
        """(V,) bool: the candidate set I of Eq. 2 on the carved cloud, with the tolerated
        number of outlier readings."""
        return s.possible & (s.violations <= self.cfg.fusion.max_outlier_readings)

    def candidate_region(self, candidates):
        """(centre, lower, upper, extent, any): the candidates' centre and box (padded by half a
        voxel, inside the workspace; the whole workspace when there is none), their extent
        (ΔX, ΔY, ΔZ) of Fig. 5 (`features.visual_extent` of the voxel centres), and whether
        any exists."""
        cfg = self.cfg
        lower, upper = jnp.asarray(cfg.workspace.lower), jnp.asarray(cfg.workspace.upper)
        mean, lo, hi, any_c = masked_box(self.grid, candidates)
        pad = 0.5 * cfg.fusion.voxel_size
        centre = jnp.where(any_c, mean, 0.5 * (lower + upper))
        box_lo = jnp.where(any_c, jnp.maximum(lo - pad, lower), lower)
        box_hi = jnp.where(any_c, jnp.minimum(hi + pad, upper), upper)
        return centre, box_lo, box_hi, hi - lo, any_c

    def _fuse(self, key, s: SearchState):
        """Clusters (fn. 2) and a new estimate (§4.3) from the state's views and readings."""
        cfg = self.cfg
        candidates = self.candidates(s)
        k_sample, k_means = jax.random.split(key)
        idx, any_c = stratified_sample(k_sample, candidates, cfg.fusion.cluster_sample)
        centres, centre_valid = masked_kmeans(
            k_means, voxel_centres(self.grid)[idx],
            jnp.broadcast_to(any_c, idx.shape), cfg.fusion.k, cfg.fusion.kmeans_iters)
        centre, lo, hi, _, _ = self.candidate_region(candidates)
        starts = jnp.stack([jnp.clip(jnp.where(s.estimate_ok, s.estimate, centre), lo, hi),
                            jnp.clip(centre, lo, hi)])
        est = best_estimate(jax.vmap(lambda p0: trilaterate(
            s.tx, s.rx, s.round_trip, s.valid, p0, cfg.localize, bounds=(lo, hi)))(starts))
        return centres, centre_valid, est

    @functools.partial(jax.jit, static_argnums=0, static_argnames="fit_plane")
    def _measure(self, key, s: SearchState, wrist, yaw, fit_plane: bool = False):
        """Simulated reading and view at a new vantage point, then `update`. Jitted: traced
        once per config (reset, step, the baselines and every evaluated method share it; on a
        CPU, tracing costs about as much as compiling)."""
        cfg, c = self.cfg, self.cfg.camera
        k_read, k_view, k_plane, k_fuse = jax.random.split(key, 4)
        task = s.task
        reading, yaw = range_with_rotation(k_read, cfg, task.tag, task.tag_axis, wrist, yaw,
                                           task.scene, task.material)
        if cfg.env.use_vision:
            depth = self.render_view(k_view, task.scene, wrist, yaw)
        else:  # static: no camera, nothing rendered; `update` ignores the image
            depth = jnp.zeros((c.height, c.width))
        return self.update(s, wrist, yaw, depth, reading, k_plane, k_fuse, fit_plane)

    def render_view(self, key: jax.Array, scene: Scene, wrist: jax.Array, yaw: jax.Array
                    ) -> jax.Array:
        """The wrist camera's simulated z-depth image (H, W) of `scene` at `wrist`, `yaw`, with
        the `camera` section's sensor noise and dropout drawn from `key`."""
        c = self.cfg.camera
        cam_pos, cam_rot = camera_pose(self.cfg, wrist, yaw)
        return render_depth(scene, cam_pos, cam_rot, self.intrinsics, c.max_range, key,
                            c.noise_coeff, c.dropout)

    def update(self, s: SearchState, wrist, yaw, depth, reading: RangeReading, k_plane, k_fuse,
               fit_plane: bool = False) -> SearchState:
        """Carve, fuse and trilaterate with a depth image (H, W) and a reading taken at `wrist`,
        `yaw`: the sensing-independent part of a step, which the robot runs on its own sensors
        (hardware/pipeline.py). Returns the state with this vantage point added.

        With `fit_plane` (static; the first view) the table plane is fitted on this view's
        cloud before carving (§3: the largest plane in the field of view) and kept.

        Args:
          s: the state before this vantage point.
          wrist: (3,) wrist position of the view and the reading (m, world).
          yaw: () gripper yaw of the reading (rad); the camera pose and antennas follow from it.
          depth: (H, W) z-depth image from the wrist camera (m), 0 where invalid (H, W:
            camera.height, camera.width); ignored without env.use_vision.
          reading: the `RangeReading` taken there (() fields).
          k_plane: PRNG key of the table-plane RANSAC (used only with `fit_plane`).
          k_fuse: PRNG key of the candidates' stratified sample and the k-means seeding.
          fit_plane: static; fit the table plane on this view first.

        Returns:
          The new `SearchState`: t advanced; the carved mask, violation counts and clusters
          updated; the estimate replaced where the fix is ok; the fix appended to the history.
        """
        cfg = self.cfg
        tx, rx, _ = antennas(cfg, wrist, yaw)
        cam_pos, cam_rot = camera_pose(cfg, wrist, yaw)
        possible = s.possible
        if cfg.env.use_vision:  # static: RFusion (RL, No Vision) never carves (§9.2b)
            if fit_plane:
                points, pvalid = deproject(depth, self.intrinsics, cam_pos, cam_rot)
                plane, _ = fit_table_plane(k_plane, points, pvalid,
                                           cfg.fusion.ransac_hypotheses,
                                           cfg.fusion.ransac_threshold)
                s = s.replace(plane=plane)
            possible = carve(self.grid, possible, depth, self.intrinsics, cam_pos, cam_rot,
                             s.plane)
        violations = add_reading(s.violations, voxel_centres(self.grid), tx, rx, reading,
                                 self.tolerance)
        slot = s.t
        s = s.replace(wrist=wrist, yaw=yaw, t=s.t + 1, possible=possible,
                      wrists=s.wrists.at[slot].set(wrist), yaws=s.yaws.at[slot].set(yaw),
                      violations=violations,
                      tx=s.tx.at[slot].set(tx), rx=s.rx.at[slot].set(rx),
                      round_trip=s.round_trip.at[slot].set(reading.round_trip),
                      snr_db=s.snr_db.at[slot].set(reading.snr_db),
                      valid=s.valid.at[slot].set(reading.valid))
        centres, centre_valid, est = self._fuse(k_fuse, s)
        fresh = est.ok & reading.valid  # only a new reading makes a new estimate (§8.2)
        s = s.replace(centres=centres, centre_valid=centre_valid,
                      estimate=jnp.where(est.ok, est.position, s.estimate),
                      estimate_ok=s.estimate_ok | est.ok,
                      history=jnp.concatenate([s.history[1:], est.position[None]]),
                      history_ok=jnp.concatenate([s.history_ok[1:], fresh[None]]))
        return s

    # --- observation, info ----------------------------------------------------------------------

    def observation(self, s: SearchState) -> jax.Array:
        """The policy input (OBS_SIZE,), float32, never NaN.

        RF-DOP (σx, σy, σz) at the candidates' centre (Eq. 3-5, capped, §4.1); the visual
        extent (ΔX, ΔY, ΔZ) of the candidates (Fig. 5); the displacement from the gripper to
        the cluster centres (Eq. 6); their three validity flags; and four extras: the fraction
        of vantage-point slots used (the episode is capped, so the value of another move
        depends on it) and the wrist position relative to the reach box's centre, normalized
        by its half-extent (a move is clipped at the box's faces, so the same action means
        different moves near them).
        """
        cfg = self.cfg
        candidates = self.candidates(s)
        centre, _, _, extent, extent_ok = self.candidate_region(candidates)
        mids = 0.5 * (s.tx + s.rx)
        sigmas, dop_ok = rf_dop(mids, 0.5 * s.round_trip, centre, s.valid,
                                cfg.features.dop_cap, cfg.features.singular_tol)
        disp, disp_ok = displacement(s.wrist, s.centres, s.centre_valid)
        lo, hi = jnp.asarray(cfg.workspace.reach_lower), jnp.asarray(cfg.workspace.reach_upper)
        wrist_rel = (s.wrist - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
        flags = jnp.stack([dop_ok, extent_ok, disp_ok]).astype(jnp.float32)
        used = (s.t / cfg.env.max_vantage_points)[None].astype(jnp.float32)
        obs = jnp.concatenate([sigmas, extent, disp, flags, used, wrist_rel]).astype(jnp.float32)
        return jnp.where(jnp.isfinite(obs), obs, 0.0)

    def _grasp_point(self, s: SearchState):
        return s.estimate.at[2].add(self.cfg.env.pregrasp_height)

    def range_sigma(self, s: SearchState) -> jax.Array:
        """(T,) m: the ranging σ of each reading under `rf.model`, for the Cramér-Rao bound of
        `info`: gaussian, `rf.sigma` (δ / 1.645; the 5% outliers left out); channel, the
        thermal bound `tof.crlb_round_trip` over every hop at the reading's SNR plus the hop
        estimate's integration gain (`channel.integration_db`), the noise the sweep adds."""
        cfg = self.cfg
        if cfg.rf.model == "gaussian":
            return jnp.full(s.snr_db.shape, cfg.rf.sigma)
        freqs = jnp.asarray(hop_frequencies(cfg.channel), jnp.float32)
        snr = 10.0 ** ((s.snr_db + cfg.channel.integration_db) / 10.0)
        return jax.vmap(lambda x: crlb_round_trip(freqs, jnp.ones(freqs.shape, bool), x))(snr)

    def info(self, s: SearchState) -> dict:
        """Ground truth for evaluation: error to the tag (x, y, z, norm), travel to the grasp
        point, vantage points used, success (§7, §9); the Cramér-Rao bound of the vantage
        points' geometry (`tof.crlb_position` at the true tag from the valid readings' antennas,
        per axis and its norm, the bound on the RMS error): "crlb" with the model's σ
        (`range_sigma`), "crlb_delta" with δ / 1.645 whatever the model (the channel model's
        multipath is fitted to that δ, `channel.multipath_scale`); and the moves after the
        start points ("moves") and those that left the wrist where it was ("rereads": the
        grid's centre action, or a move clipped to nothing at the reach box)."""
        cfg = self.cfg
        err = s.estimate - s.task.tag
        error = safe_norm(err)
        total = s.travelled + safe_norm(self._grasp_point(s) - s.wrist)
        slots = jnp.arange(s.valid.shape[0])
        read = s.valid & (slots < s.t)
        bound = crlb_position(s.task.tag, s.tx, s.rx, self.range_sigma(s), read)
        bound_delta = crlb_position(s.task.tag, s.tx, s.rx, jnp.full(read.shape, cfg.rf.sigma),
                                    read)
        moved = jnp.concatenate([jnp.ones(1, bool),
                                 safe_norm(s.wrists[1:] - s.wrists[:-1]) > 1e-6])
        is_move = (slots >= cfg.env.start_points) & (slots < s.t)
        return {"error_xyz": jnp.abs(err), "error": error, "travelled": total,
                "vantage_points": s.t, "success": s.estimate_ok & (error
                                                                  <= self.cfg.env.success_radius),
                "estimate_ok": s.estimate_ok,
                "crlb_xyz": bound, "crlb": safe_norm(bound), "crlb_delta": safe_norm(bound_delta),
                "moves": jnp.sum(is_move), "rereads": jnp.sum(is_move & ~moved),
                # the trial's initial conditions, which paired methods share (§9.2a)
                "start_wrist": s.wrists[0], "first_round_trip": s.round_trip[0]}

    # --- the API --------------------------------------------------------------------------------

    def blank_state(self, task: Task | None, wrist: jax.Array, yaw: jax.Array) -> SearchState:
        """The state at `wrist`, `yaw` before any vantage point (nothing carved or read); the
        robot passes no task (see `SearchState`)."""
        cfg = self.cfg
        t_max, v, k = cfg.env.max_vantage_points, self.grid.num_voxels, cfg.fusion.k
        hist = cfg.localize.stop_consecutive
        lower, upper = jnp.asarray(cfg.workspace.lower), jnp.asarray(cfg.workspace.upper)
        return SearchState(
            task=task, wrist=wrist, yaw=yaw, t=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool), travelled=jnp.zeros(()),
            wrists=jnp.zeros((t_max, 3)), yaws=jnp.zeros(t_max),
            tx=jnp.zeros((t_max, 3)), rx=jnp.zeros((t_max, 3)), round_trip=jnp.zeros(t_max),
            snr_db=jnp.zeros(t_max), valid=jnp.zeros(t_max, bool), plane=jnp.asarray(TABLE_PRIOR),
            possible=jnp.ones(v, bool),
            violations=jnp.zeros(v, jnp.uint8), centres=jnp.zeros((k, 3)),
            centre_valid=jnp.zeros(k, bool), estimate=0.5 * (lower + upper),
            estimate_ok=jnp.zeros((), bool), history=jnp.zeros((hist, 3)),
            history_ok=jnp.zeros(hist, bool))

    def reset(self, key: jax.Array, task: Task) -> tuple[SearchState, jax.Array]:
        """A random initial wrist pose in the reach box (§9.1) and the first vantage point;
        then `env.start_points - 1` more at random poses (§9.2b: RL, No Vision starts with
        three, since RF-DOP needs three readings)."""
        cfg = self.cfg
        k_pose, k_yaw, k_measure, k_more = jax.random.split(key, 4)
        lo, hi = jnp.asarray(cfg.workspace.reach_lower), jnp.asarray(cfg.workspace.reach_upper)
        wrist = jax.random.uniform(k_pose, (3,), minval=lo, maxval=hi)
        yaw = jax.random.uniform(k_yaw, (), maxval=jnp.deg2rad(cfg.env.start_yaw_max_deg))
        s = self.blank_state(task, wrist, yaw)
        s = self._measure(k_measure, s, wrist, yaw, fit_plane=True)
        if cfg.env.start_points > 1:
            def more(s, k):
                k_pose, k_measure = jax.random.split(k)
                target = jax.random.uniform(k_pose, (3,), minval=lo, maxval=hi)
                s = s.replace(travelled=s.travelled + safe_norm(target - s.wrist))
                return self._measure(k_measure, s, target, s.yaw), None
            s, _ = jax.lax.scan(more, s, jax.random.split(k_more, cfg.env.start_points - 1))
        return s, self.observation(s)

    def resume(self, key: jax.Array, task: Task, prior: SearchState
               ) -> tuple[SearchState, jax.Array]:
        """A localization round that starts from what earlier rounds left (ordered multi-item
        retrieval, envs/ordered.py) rather than from nothing: `prior`'s table plane and carved
        cloud, and the readings in its first `prior.t` slots (readings of this task's tag taken
        at earlier vantage points and still valid), then a first vantage point at
        `prior.wrist`, `prior.yaw`. The violation counts are recounted from those readings
        (Eq. 2); the clusters, the estimate, the stopping rule's history and the travel start
        afresh, so the rule still needs `localize.stop_consecutive` new readings.

        Args:
          key: PRNG key of the first vantage point's reading, view and fusion.
          task: the `Task` (scene now, and the tag to localize).
          prior: a `SearchState` (its task unused) with wrist, yaw, plane, possible and, in
            slots [0, t) of tx, rx, round_trip and valid, the carried readings; t must leave
            at least one slot free.

        Returns:
          (state, obs) after that first vantage point, as `reset` returns them.
        """
        s = self.blank_state(task, prior.wrist, prior.yaw)
        kept = prior.valid & (jnp.arange(prior.valid.shape[0]) < prior.t)
        points = voxel_centres(self.grid)

        def count(violations, i):
            reading = RangeReading(round_trip=prior.round_trip[i], snr_db=jnp.zeros(()),
                                   valid=kept[i])
            return add_reading(violations, points, prior.tx[i], prior.rx[i], reading,
                               self.tolerance), None
        violations, _ = jax.lax.scan(count, s.violations, jnp.arange(kept.shape[0]))
        s = s.replace(t=prior.t, plane=prior.plane, possible=prior.possible,
                      violations=violations, wrists=prior.wrists, yaws=prior.yaws,
                      tx=prior.tx, rx=prior.rx, round_trip=jnp.where(kept, prior.round_trip, 0.0),
                      snr_db=jnp.where(kept, prior.snr_db, 0.0), valid=kept)
        s = self._measure(key, s, prior.wrist, prior.yaw)
        return s, self.observation(s)

    def clip_to_reach(self, target: jax.Array) -> jax.Array:
        """A wrist target clipped to the reach box (docs/architecture.md §2)."""
        ws = self.cfg.workspace
        return jnp.clip(target, jnp.asarray(ws.reach_lower), jnp.asarray(ws.reach_upper))

    def is_done(self, s: SearchState, stopping_rule: bool = True) -> jax.Array:
        """The episode ends when the stopping rule fires (§8.2; unless `stopping_rule` is
        False, static) or the vantage-point slots run out."""
        cfg = self.cfg
        stop = should_stop(s.history, s.history_ok, cfg.localize.stop_tol,
                           cfg.localize.stop_consecutive) & stopping_rule
        return stop | (s.t >= cfg.env.max_vantage_points)

    def step(self, key: jax.Array, state: SearchState, action: jax.Array,
             stopping_rule: bool = True):
        """Move to grid point `action`, measure, fuse; `(state, obs, reward, done, info)`.

        A step on a finished episode changes nothing and pays nothing. `stopping_rule` as in
        `step_to`.
        """
        return self.step_to(key, state, state.wrist + self.actions[action], stopping_rule)

    def step_to(self, key: jax.Array, state: SearchState, target: jax.Array,
                stopping_rule: bool = True):
        """`step` to an absolute wrist position (clipped to the reach box), for scripted
        baselines such as the array scan; `stopping_rule=False` (static) ends the episode only
        when the vantage-point slots run out."""
        cfg = self.cfg
        target = self.clip_to_reach(target)
        moved = state.replace(travelled=state.travelled + safe_norm(target - state.wrist))
        new = self._measure(key, moved, target, state.yaw)
        new = new.replace(done=self.is_done(new, stopping_rule))
        new = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new)
        info = self.info(new)
        finished = new.done & ~state.done
        reward = jnp.where(finished, episode_reward(
            info["success"], info["travelled"], new.t, cfg.reward.zeta, cfg.reward.beta,
            cfg.reward.eta), 0.0)
        return new, self.observation(new), reward, new.done, info


def resets_per_step(fraction: float, batch: int) -> int:
    """Fresh starts `auto_reset` is given per step for a batch: `fraction` of it, at least one
    (`train.reset_fraction`)."""
    return max(1, min(batch, math.ceil(fraction * batch)))


def auto_reset(env: SearchEnv):
    """A batched step that restarts finished episodes from a few fresh starts per step (for
    training; the optimistic reset of purejaxql / Craftax, made exact).

    `step(key, states, actions, next_tasks) -> (states, obs, reward, done, info, live)` over a
    batch of B environments, with `next_tasks` a batch of R <= B tasks (`resets_per_step`):
    every step computes R `env.reset`s, on the given tasks with fresh keys, and hands them to
    the first R environments whose episode is over, in batch order. An environment whose
    episode is over and which got no fresh start waits, unchanged, for one in a later step; so
    every episode still starts on its own uniformly drawn task, start pose and noise, while a
    step pays R resets rather than B. reward, done and info are those of the step taken:
    `done` marks the episodes that ended in it, and `live` (B,) bool the environments that were
    in an episode (a waiting one took no step, so its transition is not one). The returned
    obs of an environment given a fresh start is its first observation.
    """
    def step(key, states, actions, next_tasks):
        batch, resets = actions.shape[0], jax.tree.leaves(next_tasks)[0].shape[0]
        if resets > batch:
            raise ValueError(f"{resets} next tasks for a batch of {batch} environments")
        k_step, k_reset = jax.random.split(key)
        live = ~states.done
        states, obs, reward, over, info = jax.vmap(env.step)(jax.random.split(k_step, batch),
                                                              states, actions)
        fresh, fresh_obs = jax.vmap(env.reset)(jax.random.split(k_reset, resets), next_tasks)
        rank = jnp.cumsum(over) - 1                 # the i-th finished environment takes start i
        restart = over & (rank < resets)
        src = jnp.where(restart, rank, 0)

        def take(new, old):
            pick = restart.reshape(restart.shape + (1,) * (old.ndim - 1))
            return jnp.where(pick, new[src], old)
        states = jax.tree.map(take, fresh, states)
        return states, take(fresh_obs, obs), reward, over & live, info, live
    return step
