"""RF-visual encoding (§4.1): RF-DOP (Eq. 3-5), visual extent (Fig. 5), displacement (Eq. 6).

Each function is written for one example with fixed-size slots and a validity mask; callers vmap.

Offers `dop_rows` and `rf_dop` (Eq. 3-5), `visual_extent` (Fig. 5) and `displacement` (Eq. 6).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def dop_rows(antenna_positions: jax.Array, half_ranges: jax.Array, centre: jax.Array,
             valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. 3: the rows (a_i - c) / R_i of A, zero in invalid slots, and the usable-slot mask.

    A slot is usable when `valid`, finite and R_i > 0.
    """
    chex.assert_rank([antenna_positions, half_ranges, centre, valid], [2, 1, 1, 1])
    chex.assert_shape(centre, (3,))
    valid = valid & jnp.all(jnp.isfinite(antenna_positions), axis=-1) & jnp.isfinite(half_ranges)
    valid = valid & (half_ranges > 0)
    r = jnp.where(valid, half_ranges, 1.0)
    a = jnp.where(valid[:, None], antenna_positions, 0.0)
    return jnp.where(valid[:, None], (a - centre) / r[:, None], 0.0), valid


def rf_dop(antenna_positions: jax.Array, half_ranges: jax.Array, centre: jax.Array,
           valid: jax.Array, cap: float = 1.0,
           singular_tol: float = 1e-6) -> tuple[jax.Array, jax.Array]:
    """RF dilution of precision (σx, σy, σz) at the candidates' centre, Eq. 3-5.

    Args:
      antenna_positions: (N, 3) antenna position a_i of each vantage point. For the bistatic
        pair pass the midpoint of tx and rx (docs/architecture.md §2; equal to Eq. 3 when tx = rx).
      half_ranges: (N,) R_i, half of each round-trip estimate.
      centre: (3,) geometric centre of the candidates (x_u, y_u, z_u).
      valid: (N,) bool mask of the slots that hold a reading.
      cap: σ returned on every axis when not ok, and the upper bound of every σ.
      singular_tol: AᵀA counts as singular when λmin / λmax < singular_tol.

    Returns:
      sigmas (3,) = sqrt(diag Q), capped at `cap`, and ok: at least three valid readings with a
      non-singular AᵀA. Never NaN, whatever the masked slots hold.
    """
    rows, valid = dop_rows(antenna_positions, half_ranges, centre, valid)
    ata = rows.T @ rows
    lam, vec = jnp.linalg.eigh(ata)
    lam_max = jnp.maximum(lam[-1], 0.0)
    nonsingular = (lam[0] > singular_tol * lam_max) & (lam_max > 0)
    ok = (jnp.sum(valid) >= 3) & nonsingular & jnp.all(jnp.isfinite(centre))
    inv_lam = jnp.where(ok, 1.0 / jnp.where(ok, lam, 1.0), 0.0)
    q_diag = jnp.sum(vec**2 * inv_lam, axis=-1)  # Eq. 4: diag((AᵀA)⁻¹) = Σ_j V_ij² / λ_j
    sigmas = jnp.sqrt(jnp.maximum(q_diag, 0.0))  # Eq. 5, per axis (fn. 4)
    return jnp.where(ok, jnp.minimum(sigmas, cap), cap), ok


def visual_extent(mask: jax.Array, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(ΔX, ΔY, ΔZ): the axis-aligned bounding box of the candidate points (Fig. 5).

    Args:
      mask: (M,) bool, the candidate points.
      points: (M, 3) their positions (voxel centres).

    Returns:
      extent (3,), zero when no point is a candidate, and ok: at least one candidate.
    """
    chex.assert_rank([mask, points], [1, 2])
    mask = mask & jnp.all(jnp.isfinite(points), axis=-1)
    hi = jnp.max(jnp.where(mask[:, None], points, -jnp.inf), axis=0)
    lo = jnp.min(jnp.where(mask[:, None], points, jnp.inf), axis=0)
    ok = jnp.any(mask)
    return jnp.where(ok, hi - lo, 0.0), ok


def displacement(gripper: jax.Array, centres: jax.Array,
                 centre_valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. 6: the mean of p_gripper - p_i over the valid cluster centres C.

    Returns the (3,) displacement, zero when no centre is valid, and that flag.
    """
    chex.assert_rank([gripper, centres, centre_valid], [1, 2, 1])
    centre_valid = centre_valid & jnp.all(jnp.isfinite(centres), axis=-1)
    count = jnp.sum(centre_valid)
    diffs = jnp.where(centre_valid[:, None], gripper - centres, 0.0)
    ok = count > 0
    return jnp.where(ok, jnp.sum(diffs, axis=0) / jnp.maximum(count, 1), 0.0), ok
