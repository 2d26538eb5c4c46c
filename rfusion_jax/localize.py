"""Robust bistatic trilateration and the stopping rule (§4.3, §8.2).

`trilaterate` minimises the robust cost ½ Σ s² ρ(r_i² / s²) of the bistatic residuals
r_i(p) = ‖p - tx_i‖ + ‖p - rx_i‖ - d_i with a fixed number of Levenberg-Marquardt steps
(iteratively reweighted, so its stationary points are those of the robust cost, as in scipy's
`least_squares(loss=...)`), inside box bounds (the candidate region). It then rejects the reading
with the largest residual while that exceeds `outlier_threshold`, up to `max_outliers` times,
refitting after each rejection ([26]).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.config import LocalizeConfig
from rfusion_jax.rf import round_trip_distance, safe_norm
from rfusion_jax.types import Estimate

_TINY = 1e-9


def robust_weight(z: jax.Array, loss: str) -> jax.Array:
    """ρ'(z) for z = (r / s)², scipy's loss definitions: the IRLS weight of each residual."""
    if loss == "linear":
        return jnp.ones_like(z)
    if loss == "soft_l1":  # ρ(z) = 2(√(1 + z) - 1)
        return 1.0 / jnp.sqrt(1.0 + z)
    if loss == "huber":  # ρ(z) = z if z <= 1 else 2√z - 1
        return jnp.where(z <= 1.0, 1.0, 1.0 / jnp.sqrt(jnp.maximum(z, 1.0)))
    if loss == "cauchy":  # ρ(z) = ln(1 + z)
        return 1.0 / (1.0 + z)
    raise ValueError(f"unknown robust loss {loss!r}")


def robust_rho(z: jax.Array, loss: str) -> jax.Array:
    """ρ(z) for the losses of `robust_weight`."""
    if loss == "linear":
        return z
    if loss == "soft_l1":
        return 2.0 * (jnp.sqrt(1.0 + z) - 1.0)
    if loss == "huber":
        return jnp.where(z <= 1.0, z, 2.0 * jnp.sqrt(jnp.maximum(z, 1.0)) - 1.0)
    if loss == "cauchy":
        return jnp.log1p(z)
    raise ValueError(f"unknown robust loss {loss!r}")


def _residuals(p, tx, rx, round_trip, mask):
    r = jax.vmap(round_trip_distance, in_axes=(None, 0, 0))(p, tx, rx) - round_trip
    return jnp.where(mask, r, 0.0)


def _cost(p, tx, rx, round_trip, mask, params: LocalizeConfig):
    s = params.loss_scale
    r = _residuals(p, tx, rx, round_trip, mask)
    return 0.5 * s**2 * jnp.sum(jnp.where(mask, robust_rho((r / s) ** 2, params.loss), 0.0))


def _jacobian(p, tx, rx, mask):
    """∂r_i/∂p = unit(p - tx_i) + unit(p - rx_i); zero rows for masked slots."""
    def unit(v):
        return v / jnp.maximum(safe_norm(v), _TINY)[..., None]
    return jnp.where(mask[:, None], unit(p - tx) + unit(p - rx), 0.0)


def _solve(p0, tx, rx, round_trip, mask, lower, upper, params: LocalizeConfig):
    """Fixed-iteration projected LM on the robust cost from p0."""
    s = params.loss_scale

    def step(carry, _):
        p, lam, cost = carry
        r = _residuals(p, tx, rx, round_trip, mask)
        w = jnp.where(mask, robust_weight((r / s) ** 2, params.loss), 0.0)
        jac = _jacobian(p, tx, rx, mask)
        hess = (jac * w[:, None]).T @ jac
        grad = (jac * w[:, None]).T @ r
        damped = hess + lam * jnp.diag(jnp.diag(hess)) + _TINY * jnp.eye(3)
        p_new = jnp.clip(p - jnp.linalg.solve(damped, grad), lower, upper)
        cost_new = _cost(p_new, tx, rx, round_trip, mask, params)
        better = jnp.isfinite(cost_new) & (cost_new < cost)
        p = jnp.where(better, p_new, p)
        lam = jnp.where(better, lam / 3.0, lam * 3.0)
        return (p, jnp.clip(lam, 1e-9, 1e9), jnp.where(better, cost_new, cost)), None

    cost0 = _cost(p0, tx, rx, round_trip, mask, params)
    (p, _, _), _ = jax.lax.scan(step, (p0, jnp.asarray(params.damping, p0.dtype), cost0),
                                None, length=params.iterations)
    return p


def trilaterate(tx: jax.Array, rx: jax.Array, round_trip: jax.Array, valid: jax.Array,
                init: jax.Array, params: LocalizeConfig,
                bounds: tuple[jax.Array, jax.Array] | None = None) -> Estimate:
    """Robust trilateration of one tag from N bistatic round trips (§4.3).

    Args:
      tx, rx: (N, 3) transmit and receive antenna positions of each vantage point.
      round_trip: (N,) measured round-trip distances d_i.
      valid: (N,) bool, slots holding a usable reading; masked slots may hold anything.
      init: (3,) starting point (the candidates' centre).
      params: iterations, robust loss and outlier rejection settings.
      bounds: optional (lower (3,), upper (3,)) box the solution is kept in (candidate region).

    Returns:
      An `Estimate`; `ok` needs `min_inliers` inliers, every inlier residual within
      `outlier_threshold`, and a well-conditioned Jacobian at the solution.
    """
    chex.assert_rank([tx, rx, round_trip, valid, init], [2, 2, 1, 1, 1])
    chex.assert_equal_shape([tx, rx])
    finite = (jnp.all(jnp.isfinite(tx), -1) & jnp.all(jnp.isfinite(rx), -1)
              & jnp.isfinite(round_trip))
    valid = valid & finite
    tx = jnp.where(valid[:, None], tx, 0.0)
    rx = jnp.where(valid[:, None], rx, 1.0)  # tx != rx in masked slots: no zero-length unit
    round_trip = jnp.where(valid, round_trip, 0.0)
    if bounds is None:
        lower = jnp.full((3,), -jnp.inf, init.dtype)
        upper = jnp.full((3,), jnp.inf, init.dtype)
    else:
        lower, upper = bounds
    init_ok = jnp.all(jnp.isfinite(init))
    p = jnp.clip(jnp.where(init_ok, init, jnp.where(jnp.isfinite(lower + upper),
                                                     0.5 * (lower + upper), 0.0)), lower, upper)

    def reject_worst(carry, _):
        p, inliers = carry
        r = jnp.abs(_residuals(p, tx, rx, round_trip, inliers))
        worst = jnp.argmax(r)
        drop = (r[worst] > params.outlier_threshold) & (jnp.sum(inliers) > params.min_inliers)
        inliers = inliers.at[worst].set(inliers[worst] & ~drop)
        p = jax.lax.cond(drop, lambda: _solve(p, tx, rx, round_trip, inliers, lower, upper,
                                              params), lambda: p)
        return (p, inliers), None

    p = _solve(p, tx, rx, round_trip, valid, lower, upper, params)
    (p, inliers), _ = jax.lax.scan(reject_worst, (p, valid), None, length=params.max_outliers)

    residuals = _residuals(p, tx, rx, round_trip, valid)
    jac = _jacobian(p, tx, rx, inliers)
    lam = jnp.linalg.eigvalsh(jac.T @ jac)
    conditioned = lam[0] > 1e-6 * jnp.maximum(lam[-1], _TINY)
    fits = jnp.all(jnp.where(inliers, jnp.abs(residuals), 0.0) <= params.outlier_threshold)
    ok = (init_ok & (jnp.sum(inliers) >= params.min_inliers) & conditioned & fits
          & jnp.all(jnp.isfinite(p)))
    return Estimate(position=jnp.where(jnp.isfinite(p), p, 0.0), residuals=residuals,
                    inliers=inliers, ok=ok)


def should_stop(estimates: jax.Array, valid: jax.Array, tol: float = 0.04,
                consecutive: int = 2) -> jax.Array:
    """The stopping rule (tol, consecutive×) of §8.2, (4 cm, 2×) by default.

    Args:
      estimates: (T, 3) position estimates in time order, the newest last (a shift register).
      valid: (T,) bool, which of them are ok estimates.
      tol: largest change of the estimate between consecutive vantage points (m).
      consecutive: the newest `consecutive` estimates must all be valid, and each must be within
        `tol` of the one before it.
    """
    chex.assert_rank([estimates, valid], [2, 1])
    if consecutive < 2 or consecutive > estimates.shape[0]:
        raise ValueError(f"consecutive={consecutive} must be in [2, {estimates.shape[0]}]")
    window = estimates[-consecutive:]
    steps = safe_norm(window[1:] - window[:-1])
    return jnp.all(valid[-consecutive:]) & jnp.all(steps < tol)
