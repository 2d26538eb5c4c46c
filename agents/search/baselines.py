"""Scripted search baselines, run through the same environment as the trained agent (§9.2).

Each is a jittable function of one environment; callers vmap.

Offers `array_scan` (the 9-point antenna array, §9.2a) and `square_scan` (RFusion (No RL,
Vision), §9.2b), both through `visit`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.search import SearchEnv, SearchState, Task
from rfusion_jax.config import Config

ARRAY_APERTURE = (0.55, 0.40)  # §9.2: 55 cm in x, 40 cm in y, 9 points


def array_scan_points(env: SearchEnv) -> jax.Array:
    """(9, 3) vantage points of the antenna-array baseline: a 3 x 3 grid spanning the §9.2
    aperture, centred on the reach box, at the middle of its height range, in boustrophedon
    order (each row reversed after the last, so that the wrist never jumps back)."""
    lo = jnp.asarray(env.cfg.workspace.reach_lower)
    hi = jnp.asarray(env.cfg.workspace.reach_upper)
    mid = 0.5 * (lo + hi)
    xs = mid[0] + ARRAY_APERTURE[0] * jnp.array([-0.5, 0.0, 0.5])
    ys = mid[1] + ARRAY_APERTURE[1] * jnp.array([-0.5, 0.0, 0.5])
    rows = [[(x, y) for x in (xs if i % 2 == 0 else xs[::-1])] for i, y in enumerate(ys)]
    return jnp.array([(x, y, mid[2]) for row in rows for (x, y) in row])


def visit(env: SearchEnv, key: jax.Array, state: SearchState, points: jax.Array) -> SearchState:
    """Take a reading at each of `points` (P, 3) in order, the stopping rule off."""
    def one(state, xs):
        k, target = xs
        state, *_ = env.step_to(k, state, target, stopping_rule=False)
        return state, None

    state, _ = jax.lax.scan(one, state, (jax.random.split(key, len(points)), points))
    return state


def require_array_scan(cfg: Config) -> None:
    """Raises `ValueError` naming env.max_vantage_points when the array scan cannot run in
    `cfg`'s environment (it needs the start and 9 points)."""
    if cfg.env.max_vantage_points < 10:
        raise ValueError("the array scan needs env.max_vantage_points >= 10 "
                         f"(the start and 9 points), got {cfg.env.max_vantage_points}")


def array_scan(env: SearchEnv, key: jax.Array, task: Task) -> SearchState:
    """The 9-point array scan (§9.2): visit every point, trilaterate from all the readings,
    then (in `env.info`) move to the estimate. The stopping rule is off: the scan always takes
    its nine readings, after the one at the random start pose."""
    require_array_scan(env.cfg)
    k_reset, k_run = jax.random.split(key)
    state, _ = env.reset(k_reset, task)
    return visit(env, k_run, state, array_scan_points(env))


SQUARE_SIDE = 0.6  # §9.2b: RFusion (No RL, Vision) visits the corners of a 0.6 m square


def square_points(env: SearchEnv, state: SearchState) -> jax.Array:
    """(4, 3) corners of the §9.2b square centred (in x-y) on the candidates' mean, at the
    wrist's height, as a tour that starts at the corner nearest the wrist."""
    centre = env.candidate_region(env.candidates(state))[0]
    corners = centre[:2] + 0.5 * SQUARE_SIDE * jnp.array(
        [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    first = jnp.argmin(jnp.sum((corners - state.wrist[:2]) ** 2, axis=-1))
    corners = jnp.roll(corners, -first, axis=0)
    return jnp.concatenate([corners, jnp.full((4, 1), state.wrist[2])], axis=-1)


def square_scan(env: SearchEnv, key: jax.Array, task: Task) -> SearchState:
    """RFusion (No RL, Vision), §9.2b: geometric fusion at the random start, then the four
    corners of a 0.6 m square around the candidates' mean; it stops after the fifth reading.
    Localization stays constrained by the fusion (the candidates' box) as in RFusion."""
    if env.cfg.env.max_vantage_points < 5:
        raise ValueError("the square scan needs env.max_vantage_points >= 5, got "
                         f"{env.cfg.env.max_vantage_points}")
    k_reset, k_run = jax.random.split(key)
    state, _ = env.reset(k_reset, task)
    return visit(env, k_run, state, square_points(env, state))
