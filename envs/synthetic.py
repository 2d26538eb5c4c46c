"""RF-only search for one tag in a synthetic geometry (no camera): the foundation demo.

A wrist starts in the reach box; at each vantage point it ranges the tag (rotating the gripper
when polarization mismatch drops the SNR below threshold, §4.3), trilaterates (§4.3), tests the
stopping rule (§8.2) and, if not done, moves to the point of the 75-point action grid (§4.2,
fn. 6) that best trades RF-DOP (Eq. 3-5) against travel. Once stopped it moves to the pre-grasp
pose above the estimate and is paid R = ζ - β d - η N (§4.2). Everything is one jitted
`lax.scan` over fixed vantage-point slots; `jax.vmap` runs many episodes at once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfusion_jax.config import Config
from rfusion_jax.features import dop_rows
from rfusion_jax.localize import best_estimate, should_stop, trilaterate
from rfusion_jax.reward import episode_reward, path_length
from rfusion_jax.rf import safe_norm, sample_range
from rfusion_jax.types import pytree_dataclass

_RIDGE = 0.05  # regulariser of AᵀA in the greedy policy's DOP score


def action_grid(cfg: Config) -> jax.Array:
    """(A, 3) wrist displacements of the action grid centred at the wrist (§4.2, fn. 6)."""
    axes = [jnp.linspace(-g / 2, g / 2, n)
            for g, n in zip(cfg.env.action_grid, cfg.env.grid_shape)]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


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


@pytree_dataclass
class Episode:
    """The history of one synthetic search, in vantage-point slots."""

    wrist: jax.Array        # (T, 3) vantage points (slot 0: the start pose)
    yaw: jax.Array          # (T,) gripper yaw at each reading
    round_trip: jax.Array   # (T,) readings, 0 where invalid
    valid: jax.Array        # (T,) a reading was taken and is valid
    visited: jax.Array      # (T,) the wrist went there
    estimate: jax.Array     # (T, 3) estimate after each vantage point
    estimate_ok: jax.Array  # (T,)
    final: jax.Array        # (3,) the estimate grasped at
    error: jax.Array        # () ‖final - tag‖ (m)
    travelled: jax.Array    # () start -> vantage points -> pre-grasp (m)
    n_vantage: jax.Array    # () vantage points used
    stopped: jax.Array      # () the stopping rule fired (else the slots ran out)
    reward: jax.Array       # ()


def _range_with_rotation(key, cfg: Config, tag, tag_axis, wrist, yaw):
    """Ranges, rotating the gripper by `rotation_step_deg` while the reading is invalid (§4.3)."""
    tries = cfg.env.max_rotations + 1
    yaws = yaw + jnp.deg2rad(cfg.env.rotation_step_deg) * jnp.arange(tries)

    def one(k, y):
        tx, rx, axis = antennas(cfg, wrist, y)
        return sample_range(k, tag, tx, rx, tag_axis, axis, cfg.rf)

    readings = jax.vmap(one)(jax.random.split(key, tries), yaws)
    first = jnp.argmax(readings.valid)  # 0 when none is valid
    return jax.tree.map(lambda x: x[first], readings), yaws[first]


def _greedy_dop_target(cfg: Config, wrist, mids, half, valid, slot, centre, dop_weight):
    """The grid point minimising detour + dop_weight · DOP_RF after one more reading there."""
    lower, upper = jnp.asarray(cfg.workspace.reach_lower), jnp.asarray(cfg.workspace.reach_upper)
    targets = jnp.clip(wrist + action_grid(cfg), lower, upper)
    pregrasp = centre.at[2].add(cfg.env.pregrasp_height)

    def score(q):
        rows, _ = dop_rows(mids.at[slot].set(q),
                           half.at[slot].set(jnp.maximum(safe_norm(q - centre), 1e-3)),
                           centre, valid.at[slot].set(True))
        # Eq. 4-5 with a small ridge, so that the first readings already prefer spread.
        dop = jnp.sqrt(jnp.trace(jnp.linalg.inv(rows.T @ rows + _RIDGE * jnp.eye(3))))
        detour = safe_norm(q - wrist) + safe_norm(q - pregrasp) - safe_norm(wrist - pregrasp)
        return detour + dop_weight * dop

    # Re-measuring from where the wrist stands adds no aperture: always move.
    scores = jnp.where(safe_norm(targets - wrist) > 1e-3, jax.vmap(score)(targets), jnp.inf)
    return targets[jnp.argmin(scores)]


def run_episode(key: jax.Array, cfg: Config, tag: jax.Array, tag_axis: jax.Array,
                start: jax.Array, dop_weight: float = 0.3) -> Episode:
    """One RF-only search episode with the greedy DOP policy (see the module docstring)."""
    t_max = cfg.env.max_vantage_points
    lower, upper = jnp.asarray(cfg.workspace.lower), jnp.asarray(cfg.workspace.upper)
    prior = 0.5 * (lower + upper)
    z3 = jnp.zeros((t_max, 3))
    init = dict(wrist=start, yaw=jnp.zeros(()), done=jnp.asarray(False),
                wrists=z3, yaws=jnp.zeros(t_max), tx=z3, rx=z3, rt=jnp.zeros(t_max),
                valid=jnp.zeros(t_max, bool), visited=jnp.zeros(t_max, bool),
                est=z3, est_ok=jnp.zeros(t_max, bool), last=prior, stopped=jnp.asarray(False))

    def step(s, inputs):
        t, k = inputs
        live = ~s["done"]
        reading, yaw = _range_with_rotation(k, cfg, tag, tag_axis, s["wrist"], s["yaw"])
        tx, rx, _ = antennas(cfg, s["wrist"], yaw)
        put = lambda buf, x: buf.at[t].set(jnp.where(live, x, buf[t]))
        s = dict(s, wrists=put(s["wrists"], s["wrist"]), yaws=put(s["yaws"], yaw),
                 tx=put(s["tx"], tx), rx=put(s["rx"], rx), rt=put(s["rt"], reading.round_trip),
                 valid=put(s["valid"], reading.valid), visited=put(s["visited"], True))
        est = best_estimate(jax.vmap(lambda p0: trilaterate(
            s["tx"], s["rx"], s["rt"], s["valid"], p0, cfg.localize, bounds=(lower, upper)))(
                jnp.stack([s["last"], prior])))
        # Only a new valid reading makes a new estimate for the stopping rule.
        fresh = est.ok & reading.valid
        s = dict(s, est=put(s["est"], est.position), est_ok=put(s["est_ok"], fresh))
        # Newest-last history of this episode's estimates for the stopping rule.
        order = (jnp.arange(t_max) + t + 1) % t_max
        stop = should_stop(s["est"][order], s["est_ok"][order] & s["visited"][order],
                           cfg.localize.stop_tol, cfg.localize.stop_consecutive)
        last = jnp.where(live & fresh, est.position, s["last"])
        centre = jnp.where(est.ok, est.position, s["last"])
        target = _greedy_dop_target(cfg, s["wrist"], 0.5 * (s["tx"] + s["rx"]), 0.5 * s["rt"],
                                    s["valid"], jnp.minimum(t + 1, t_max - 1), centre,
                                    dop_weight)
        done = s["done"] | stop | (t == t_max - 1)
        s = dict(s, last=last, stopped=s["stopped"] | (live & stop), done=done,
                 wrist=jnp.where(done, s["wrist"], target), yaw=jnp.where(done, s["yaw"], yaw))
        return s, None

    keys = jax.random.split(key, t_max)
    s, _ = jax.lax.scan(step, init, (jnp.arange(t_max), keys))
    final = s["last"]
    pregrasp = final.at[2].add(cfg.env.pregrasp_height)
    waypoints = jnp.concatenate([s["wrists"], pregrasp[None]])
    travelled = path_length(waypoints, jnp.concatenate([s["visited"], jnp.ones(1, bool)]))
    n_vantage = jnp.sum(s["visited"])
    error = safe_norm(final - tag)
    success = error <= cfg.env.success_radius
    reward = episode_reward(success, travelled, n_vantage, cfg.reward.zeta, cfg.reward.beta,
                            cfg.reward.eta)
    return Episode(wrist=s["wrists"], yaw=s["yaws"], round_trip=s["rt"], valid=s["valid"],
                   visited=s["visited"], estimate=s["est"], estimate_ok=s["est_ok"],
                   final=final, error=error, travelled=travelled, n_vantage=n_vantage,
                   stopped=s["stopped"], reward=reward)


def sample_problem(key: jax.Array, cfg: Config):
    """A random tag (position, dipole axis) in the workspace and a start in the reach box."""
    k_tag, k_axis, k_start = jax.random.split(key, 3)
    tag = jax.random.uniform(k_tag, (3,), minval=jnp.asarray(cfg.workspace.lower),
                             maxval=jnp.asarray(cfg.workspace.upper))
    # A dipole at a random yaw, tilted up to 30° from the table (tags on items lying on it).
    yaw, tilt = jax.random.uniform(k_axis, (2,), minval=jnp.array([0.0, -jnp.pi / 6]),
                                   maxval=jnp.array([jnp.pi, jnp.pi / 6]))
    axis = jnp.array([jnp.cos(yaw) * jnp.cos(tilt), jnp.sin(yaw) * jnp.cos(tilt), jnp.sin(tilt)])
    start = jax.random.uniform(k_start, (3,), minval=jnp.asarray(cfg.workspace.reach_lower),
                               maxval=jnp.asarray(cfg.workspace.reach_upper))
    return tag, axis, start
