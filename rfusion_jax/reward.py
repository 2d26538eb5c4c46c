"""The episode reward R = ζ - β d_total - η N_actions (§4.2, fn. 5 and 8)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.rf import safe_norm


def path_length(waypoints: jax.Array, valid: jax.Array) -> jax.Array:
    """Length of the straight-line path through the valid waypoints, in slot order.

    Args:
      waypoints: (T, 3) positions; invalid slots are skipped (the path joins the valid ones).
      valid: (T,) bool.
    """
    chex.assert_rank([waypoints, valid], [2, 1])
    valid = valid & jnp.all(jnp.isfinite(waypoints), axis=-1)
    # Carry the last valid waypoint forward so that gaps add no length.
    def step(last, wp_ok):
        wp, ok = wp_ok
        seg = jnp.where(ok & last[1], safe_norm(wp - last[0]), 0.0)
        new_last = (jnp.where(ok, wp, last[0]), last[1] | ok)
        return new_last, seg
    init = (jnp.zeros(3, waypoints.dtype), jnp.asarray(False))
    _, segs = jax.lax.scan(step, init, (jnp.where(valid[:, None], waypoints, 0.0), valid))
    return jnp.sum(segs)


def episode_reward(success: jax.Array, travelled: jax.Array, n_actions: jax.Array,
                   zeta: float = 5.0, beta: float = 1.0, eta: float = 0.1) -> jax.Array:
    """R = ζ - β d_total - η N_actions when the grasp would close on the target, else 0.

    Args:
      success: () bool, the grasp at the estimate would close on the target (fn. 8).
      travelled: () d_total, metres from the initial pose through every vantage point to the
        grasping point (§4.2).
      n_actions: () number of vantage points.
      zeta, beta, eta: the weights (fn. 5: 5, 1 per metre, 0.1); may be traced (sweeps).
    """
    reward = zeta - beta * travelled - eta * n_actions
    return jnp.where(success & jnp.isfinite(reward), reward, 0.0)
