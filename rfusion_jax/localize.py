"""Robust bistatic trilateration and the stopping rule (§4.3, §8.2).

`trilaterate` minimises the robust cost ½ Σ s² ρ(r_i² / s²) of the bistatic residuals
r_i(p) = ‖p - tx_i‖ + ‖p - rx_i‖ - d_i with a fixed number of Levenberg-Marquardt steps on
scipy's robust-loss model (`least_squares(loss=...)`, same ρ and scale), kept inside box bounds
(the candidate region). Outlier rejection ([26]) drops at most `max_outliers` readings:
1. screening fits under a redescending loss (`screen_loss`, Cauchy), which gross outliers hardly
   pull, start from the prior and from the robust fit to every reading; the one of lower
   screening cost drops its largest residuals beyond `outlier_threshold`. (From the prior alone
   it fails when the prior is far; from the robust fit alone, when two outliers pull that fit
   the same way.)
2. a refit under `loss` on the rest, then, while the largest residual is beyond the threshold,
   that reading is dropped and the fit redone;
3. dropped readings that agree with the final fit are re-admitted for one last refit.

Also offers `best_estimate` (the best fix of several starts), the stopping rule `should_stop`
(§8.2), and the helpers `robust_loss` and `solve_3x3`.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.config import LocalizeConfig
from rfusion_jax.rf import round_trip_distance, safe_norm
from rfusion_jax.types import Estimate

_TINY = 1e-9
_LAM_UP, _LAM_DOWN = 10.0, 3.0  # LM damping after a rejected / an accepted step
_CURV_FLOOR = 1e-4  # smallest curvature weight of a residual


def robust_loss(z: jax.Array, loss: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(ρ, ρ', ρ'') at z = (r / s)² for scipy's loss definitions."""
    if loss == "linear":
        one = jnp.ones_like(z)
        return z, one, 0.0 * one
    if loss == "soft_l1":  # ρ = 2(√(1 + z) - 1)
        t = 1.0 + z
        return 2.0 * (jnp.sqrt(t) - 1.0), t**-0.5, -0.5 * t**-1.5
    if loss == "huber":  # ρ = z for z <= 1, else 2√z - 1
        zc = jnp.maximum(z, 1.0)
        inner = z <= 1.0
        return (jnp.where(inner, z, 2.0 * jnp.sqrt(zc) - 1.0), jnp.where(inner, 1.0, zc**-0.5),
                jnp.where(inner, 0.0, -0.5 * zc**-1.5))
    if loss == "cauchy":  # ρ = ln(1 + z)
        t = 1.0 + z
        return jnp.log1p(z), 1.0 / t, -1.0 / t**2
    raise ValueError(f"unknown robust loss {loss!r}")


def _residuals(p, tx, rx, round_trip, mask):
    r = jax.vmap(round_trip_distance, in_axes=(None, 0, 0))(p, tx, rx) - round_trip
    return jnp.where(mask, r, 0.0)


def _cost(p, tx, rx, round_trip, mask, params: LocalizeConfig):
    s = params.loss_scale
    r = _residuals(p, tx, rx, round_trip, mask)
    rho, _, _ = robust_loss((r / s) ** 2, params.loss)
    return 0.5 * s**2 * jnp.sum(jnp.where(mask, rho, 0.0))


def _jacobian(p, tx, rx, mask):
    """∂r_i/∂p = unit(p - tx_i) + unit(p - rx_i); zero rows for masked slots."""
    def unit(v):
        return v / jnp.maximum(safe_norm(v), _TINY)[..., None]
    return jnp.where(mask[:, None], unit(p - tx) + unit(p - rx), 0.0)


def solve_3x3(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for a (3, 3) matrix, by its adjugate (Cramer's rule): elementwise, so the
    LM steps of a batch fuse instead of calling a batched LU solver every iteration. For the
    damped, positive definite normal matrices of `_solve`; a singular `a` gives x = 0."""
    cof = jnp.stack([jnp.cross(a[1], a[2]), jnp.cross(a[2], a[0]), jnp.cross(a[0], a[1])])
    det = jnp.dot(a[0], cof[0])                          # cof.T is the adjugate: a⁻¹ = cofᵀ / det
    ok = jnp.abs(det) > 0
    return jnp.where(ok, cof.T @ b / jnp.where(ok, det, 1.0), 0.0)


def _solve(p0, tx, rx, round_trip, mask, lower, upper, params: LocalizeConfig):
    """Fixed-iteration projected LM on the robust cost from p0."""
    s = params.loss_scale

    def step(carry, _):
        p, lam, cost = carry
        r = _residuals(p, tx, rx, round_trip, mask)
        z = (r / s) ** 2
        _, rho1, rho2 = robust_loss(z, params.loss)
        jac = _jacobian(p, tx, rx, mask)
        # Gauss-Newton on the robust cost: gradient Jᵀρ'r and curvature Jᵀ(ρ' + 2ρ''z)J, the
        # latter floored as scipy's least_squares does (Triggs et al.); plain IRLS would use
        # ρ' alone and crawl wherever residuals sit beyond the loss scale.
        curv = jnp.where(mask, jnp.maximum(rho1 + 2.0 * rho2 * z, _CURV_FLOOR), 0.0)
        hess = (jac * curv[:, None]).T @ jac
        grad = (jac * jnp.where(mask, rho1, 0.0)[:, None]).T @ r
        damped = hess + lam * jnp.diag(jnp.diag(hess)) + _TINY * jnp.eye(3)
        step = -solve_3x3(damped, grad)
        step = step * jnp.minimum(1.0, params.max_step / jnp.maximum(safe_norm(step), _TINY))
        p_new = jnp.clip(p + step, lower, upper)
        cost_new = _cost(p_new, tx, rx, round_trip, mask, params)
        better = jnp.isfinite(cost_new) & (cost_new < cost)
        p = jnp.where(better, p_new, p)
        lam = jnp.where(better, lam / _LAM_DOWN, lam * _LAM_UP)
        return (p, jnp.clip(lam, 1e-9, 1e9), jnp.where(better, cost_new, cost)), None

    cost0 = _cost(p0, tx, rx, round_trip, mask, params)
    (p, _, _), _ = jax.lax.scan(step, (p0, jnp.asarray(params.damping, p0.dtype), cost0),
                                None, length=params.iterations)
    return p


def _worst_beyond(abs_res, valid, params: LocalizeConfig):
    """The up to `max_outliers` largest residuals beyond `outlier_threshold`, leaving at least
    `min_inliers` valid readings."""
    rank = jnp.argsort(jnp.argsort(-jnp.where(valid, abs_res, -1.0)))  # 0 = largest
    budget = jnp.minimum(params.max_outliers, jnp.sum(valid) - params.min_inliers)
    return valid & (abs_res > params.outlier_threshold) & (rank < budget)


# jitted: one trace per shape and `params`, shared by every program that localizes (on a CPU,
# tracing costs about as much as compiling)
@functools.partial(jax.jit, static_argnames="params")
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

    def solve(start, mask, par=params):
        return _solve(start, tx, rx, round_trip, mask, lower, upper, par)

    def refit(carry, stage):
        """Stage 0: fit the inliers as they are; 1..max_outliers: drop the worst residual if
        it is beyond the threshold, then fit; the last: re-admit the dropped readings that
        agree with the fit, then fit. One LM program for all, run max_outliers + 2 times."""
        p, inliers = carry
        r = jnp.abs(_residuals(p, tx, rx, round_trip, inliers))
        worst = jnp.argmax(r)
        drop = ((stage >= 1) & (stage <= params.max_outliers)
                & (r[worst] > params.outlier_threshold) & (jnp.sum(inliers) > params.min_inliers)
                & (jnp.sum(valid) - jnp.sum(inliers) < params.max_outliers))
        inliers = inliers.at[worst].set(inliers[worst] & ~drop)
        agree = jnp.abs(_residuals(p, tx, rx, round_trip, valid)) <= params.outlier_threshold
        inliers = jnp.where(stage == params.max_outliers + 1, inliers | (valid & agree), inliers)
        return (solve(p, inliers), inliers), None

    # 1. Screen under a redescending loss from two starts; keep the lower screening cost.
    screen = dataclasses.replace(params, loss=params.screen_loss)
    starts = jnp.stack([p, solve(p, valid)])
    ends = jax.vmap(lambda q: solve(q, valid, screen))(starts)
    costs = jax.vmap(lambda q: _cost(q, tx, rx, round_trip, valid, screen))(ends)
    p = ends[jnp.argmin(costs)]
    inliers = valid & ~_worst_beyond(jnp.abs(_residuals(p, tx, rx, round_trip, valid)), valid,
                                     params)
    # 2. Refit under `loss`, then drop the worst residual while it is beyond the threshold;
    # 3. re-admit rejected readings that agree with the fit, and refit once more (`refit`).
    (p, inliers), _ = jax.lax.scan(refit, (p, inliers), jnp.arange(params.max_outliers + 2))

    residuals = _residuals(p, tx, rx, round_trip, valid)
    jac = _jacobian(p, tx, rx, inliers)
    lam = jnp.linalg.eigvalsh(jac.T @ jac)
    conditioned = lam[0] > 1e-6 * jnp.maximum(lam[-1], _TINY)
    fits = jnp.all(jnp.where(inliers, jnp.abs(residuals), 0.0) <= params.outlier_threshold)
    ok = (init_ok & (jnp.sum(inliers) >= params.min_inliers) & conditioned & fits
          & jnp.all(jnp.isfinite(p)))
    return Estimate(position=jnp.where(jnp.isfinite(p), p, 0.0), residuals=residuals,
                    inliers=inliers, ok=ok)


def best_estimate(estimates: Estimate) -> Estimate:
    """The best of a batch of estimates (leading axis), e.g. from several starts: ok first,
    then the most inliers, then the smallest sum of squared inlier residuals."""
    ssr = jnp.sum(jnp.where(estimates.inliers, estimates.residuals**2, 0.0), axis=-1)
    n_inliers = jnp.sum(estimates.inliers, axis=-1)
    best = jnp.lexsort((ssr, -n_inliers, ~estimates.ok))[0]
    return jax.tree.map(lambda x: x[best], estimates)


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
