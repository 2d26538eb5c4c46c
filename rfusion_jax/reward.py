"""The episode reward R = ζ - β d_total - η N_actions (§4.2, fn. 5 and 8).

`episode_reward` computes it for a finished episode: R when the grasp would close on the
target, else 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
