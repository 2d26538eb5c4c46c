"""Bistatic RFID ranging: geometry, noise, SNR and polarization (§3 Step 1, §4.3, §6.1).

The transmit and receive antennas are separate (fn. 11), so a round-trip distance places the tag
on a spheroid with foci tx and rx; with tx = rx it is Eq. 1's sphere of radius d / 2.

Offers `round_trip_distance`, `polarization_coupling`, `snr_db` and `sample_range` (one noisy
`RangeReading`), and the norms `squared_norm` and `safe_norm` that the other modules use.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.config import RFConfig
from rfusion_jax.types import RangeReading

_EPS = 1e-12


def squared_norm(x: jax.Array) -> jax.Array:
    """‖x‖² over the last axis, summed component by component (the axis is short: 3 in every
    use): an elementwise sum that XLA fuses with its neighbours, where a reduction over a short
    minor axis runs as a slow loop of its own (40x slower over the voxel grid on a CPU)."""
    return sum(x[..., k] * x[..., k] for k in range(x.shape[-1]))


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """‖x‖ along `axis` with a finite gradient at 0 (`squared_norm`)."""
    sq = squared_norm(jnp.moveaxis(x, axis, -1))
    return jnp.where(sq > _EPS, jnp.sqrt(jnp.maximum(sq, _EPS)), 0.0)


def round_trip_distance(p: jax.Array, tx: jax.Array, rx: jax.Array) -> jax.Array:
    """‖p - tx‖ + ‖p - rx‖ (the spheroid of fn. 11; 2‖p - P_Ant‖ of Eq. 1 when tx = rx)."""
    return safe_norm(p - tx) + safe_norm(p - rx)


def polarization_coupling(p: jax.Array, antenna: jax.Array, tag_axis: jax.Array,
                          antenna_axis: jax.Array) -> jax.Array:
    """Power coupling in [0, 1] between a linear antenna and the tag's dipole across one link.

    Both axes are projected onto the plane normal to the line of sight; the result is
    |t_⊥|² cos²ψ, i.e. the dipole's sin²θ pattern times the polarization loss factor cos²ψ of
    the angle ψ between the two projected axes (§4.3).
    """
    chex.assert_shape([p, antenna, tag_axis, antenna_axis], (3,))
    los = p - antenna
    los = los / jnp.maximum(safe_norm(los), _EPS)
    t = tag_axis / jnp.maximum(safe_norm(tag_axis), _EPS)
    a = antenna_axis / jnp.maximum(safe_norm(antenna_axis), _EPS)
    t_perp = t - jnp.dot(t, los) * los
    a_perp = a - jnp.dot(a, los) * los
    return jnp.clip(jnp.dot(t_perp, a_perp) ** 2 / jnp.maximum(jnp.dot(a_perp, a_perp), _EPS),
                    0.0, 1.0)


def snr_db(p: jax.Array, tx: jax.Array, rx: jax.Array, tag_axis: jax.Array,
           antenna_axis: jax.Array, params: RFConfig) -> jax.Array:
    """Backscatter SNR: power ∝ c_tx c_rx / (d_tx² d_rx²), referenced to `params.snr_ref_db`.

    The same linear polarization `antenna_axis` is used by both wrist antennas.

    Args:
      p: (3,) tag position (m, world).
      tx: (3,) transmit antenna position (m, world; `envs.search.antennas`).
      rx: (3,) receive antenna position (m, world).
      tag_axis: (3,) the tag's dipole axis (any length).
      antenna_axis: (3,) the antennas' linear polarization axis (any length).
      params: the `rf` config section (snr_ref_db, ref_distance, coupling_floor).

    Returns:
      () SNR in dB: snr_ref_db − 20 log10(d_tx d_rx / ref_distance²) + 10 log10(coupling), the
      coupling floored at `params.coupling_floor`.
    """
    d_tx = jnp.maximum(safe_norm(p - tx), _EPS)
    d_rx = jnp.maximum(safe_norm(p - rx), _EPS)
    coupling = (polarization_coupling(p, tx, tag_axis, antenna_axis)
                * polarization_coupling(p, rx, tag_axis, antenna_axis))
    spreading_db = 20.0 * jnp.log10(d_tx * d_rx / params.ref_distance**2)
    return (params.snr_ref_db - spreading_db
            + 10.0 * jnp.log10(jnp.maximum(coupling, params.coupling_floor)))


def sample_range(key: jax.Array, p: jax.Array, tx: jax.Array, rx: jax.Array,
                 tag_axis: jax.Array, antenna_axis: jax.Array,
                 params: RFConfig) -> RangeReading:
    """A noisy round-trip reading of a tag at `p` from antennas at `tx`, `rx`.

    Gaussian error with σ = δ / 1.645 (90% within δ, fn. 1), plus with probability
    `params.outlier_rate` a multipath outlier that lengthens the path by U(0, outlier_max).
    `valid = snr_db >= params.snr_threshold_db` (§4.3, §6.1); a non-finite input gives an
    invalid, all-zero reading.

    Args:
      key: PRNG key for the noise and the outlier draw.
      p: (3,) tag position (m, world).
      tx: (3,) transmit antenna position (m, world; `envs.search.antennas`).
      rx: (3,) receive antenna position (m, world).
      tag_axis: (3,) the tag's dipole axis.
      antenna_axis: (3,) the antennas' linear polarization axis.
      params: the `rf` config section (σ = delta / 1.645 as `sigma`, outlier_rate, outlier_max,
        snr_threshold_db and the `snr_db` terms).

    Returns:
      `RangeReading` of () arrays: round_trip (m, 0 when invalid), snr_db (dB, 0 when not
      finite) and valid (bool).
    """
    chex.assert_shape([p, tx, rx, tag_axis, antenna_axis], (3,))
    k_noise, k_outlier, k_extra = jax.random.split(key, 3)
    true = round_trip_distance(p, tx, rx)
    noise = params.sigma * jax.random.normal(k_noise, dtype=true.dtype)
    is_outlier = jax.random.bernoulli(k_outlier, params.outlier_rate)
    extra = jax.random.uniform(k_extra, dtype=true.dtype, maxval=params.outlier_max)
    measured = true + noise + jnp.where(is_outlier, extra, 0.0)
    snr = snr_db(p, tx, rx, tag_axis, antenna_axis, params)
    finite = jnp.isfinite(measured) & jnp.isfinite(snr)
    valid = finite & (snr >= params.snr_threshold_db)
    return RangeReading(round_trip=jnp.where(valid, measured, 0.0),
                        snr_db=jnp.where(finite, snr, 0.0),
                        valid=valid)
