"""Time of flight from a tag's wideband channel (§6.1, after RFind [30]): one estimator for the
simulated channel (`rfusion_jax.channel`) and for both radios (`hardware.ranging`).

A path of round trip d turns the channel at hop f_k by a(d)_k = exp(-j ω_k d), ω_k = 2π f_k / c.
`estimate_round_trip` fits two such paths to the measured h_k over the valid hops:
1. a matched filter over `candidates` round trips in [0, max_round_trip] (every delay stays
   in this range), written as one
   matrix product E (N, K) @ (w ⊙ h), E_nk = exp(+j ω_k d_n), and its strongest candidate;
2. a second path, the strongest candidate of the matched filter of the residual;
3. `refine_rounds` rounds of continuous refinement: each path's delay by Newton steps on its own
   matched-filter power |a(d)ᴴ W r_i|² of the residual r_i of the other path, then both
   amplitudes by weighted least squares (a 2 x 2 system, lightly regularized);
4. a second path within the noise (3σ of an amplitude) is dropped and the first refitted
   alone;
5. first-path selection: of the paths with at least `first_path_fraction` of the strongest
   amplitude, the earliest. A second path closer to the first than `min_separation`
   resolutions c / B (B: the valid hops' span) is not resolvable and is merged into it.
Hops are masked, never dropped, so any hop set (the 10 hops of §6.1, an LLRP reader's scrambled
hop table, padded to a fixed size) keeps one static shape.

Also `crlb_round_trip` (the Cramér-Rao bound of one path's delay) and `crlb_position` (the
bound on a position from the readings of several vantage points).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.config import ChannelConfig
from rfusion_jax.types import pytree_dataclass

C = 299_792_458.0  # m/s
_EPS = 1e-12
_NEWTON_STEPS = 2  # Newton steps per path per round


@pytree_dataclass
class TofEstimate:
    """The estimator's answer for one channel (() fields unless noted)."""

    round_trip: jax.Array  # m: the first path's round trip (0 when not ok)
    delays: jax.Array      # (2,) m: both paths' round trips
    amplitudes: jax.Array  # (2,) complex: both paths' amplitudes (0 for a merged second path)
    ok: jax.Array          # bool: at least two valid hops and a finite fit


def hop_frequencies(cfg: ChannelConfig) -> np.ndarray:
    """(K,) float64 Hz: hop_start, hop_start + hop_step, ... up to hop_stop (§6.1: 10 hops)."""
    count = int(np.floor((cfg.hop_stop - cfg.hop_start) / cfg.hop_step + 1e-9)) + 1
    return cfg.hop_start + cfg.hop_step * np.arange(count)


def steering(freqs: jax.Array, d: jax.Array) -> jax.Array:
    """(..., K) complex a(d) = exp(-j 2π f_k d / c) for round trips d (...,)."""
    return jnp.exp(-1j * (2.0 * jnp.pi / C) * freqs * d[..., None])


def _power_newton(omega, wr, d, max_step, top):
    """Newton steps up the matched-filter power g(d) = |Σ_k w_k r_k e^{jω_k d}|² from d, kept
    in [0, top]; a step never exceeds `max_step` and goes uphill where g is not concave."""
    for _ in range(_NEWTON_STEPS):
        z = wr * jnp.exp(1j * omega * d)
        s0, s1, s2 = jnp.sum(z), jnp.sum(1j * omega * z), jnp.sum(-(omega**2) * z)
        g1 = 2.0 * jnp.real(jnp.conj(s0) * s1)
        g2 = 2.0 * jnp.real(jnp.conj(s1) * s1 + jnp.conj(s0) * s2)
        step = jnp.where(g2 < 0, -g1 / jnp.where(g2 < 0, g2, -1.0), jnp.sign(g1) * max_step)
        d = jnp.clip(d + jnp.clip(step, -max_step, max_step), 0.0, top)
    return d


def _amplitudes(freqs, w, h, delays, keep2):
    """Weighted least-squares amplitudes of the two paths at `delays` (the second 0 unless
    `keep2`): (AᴴWA + λI) α = AᴴWh, λ a 1e-4 fraction of the hop weight."""
    a = steering(freqs, delays) * jnp.stack([1.0, keep2.astype(jnp.float32)])[:, None]
    g = jnp.einsum("ik,jk->ij", jnp.conj(a), a * w) + 1e-4 * jnp.sum(w) * jnp.eye(2)
    b = jnp.conj(a) @ (w * h)
    det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]                     # Cramer's rule, 2 x 2
    amps = jnp.stack([g[1, 1] * b[0] - g[0, 1] * b[1], g[0, 0] * b[1] - g[1, 0] * b[0]]) / det
    return amps * jnp.stack([1.0, keep2.astype(jnp.float32)])


def estimate_round_trip(freqs: jax.Array, channel: jax.Array, valid: jax.Array,
                        cfg: ChannelConfig) -> TofEstimate:
    """The first path's round trip of a wideband channel (see the module docstring).

    Args:
      freqs: (K,) Hz of each hop (any order, repeats allowed).
      channel: (K,) complex round-trip channel h_k ∝ exp(-j 2π f_k d / c).
      valid: (K,) bool: hops that count (SNR above threshold, not padding).
      cfg: the `channel` section (max_round_trip, candidates, refine_rounds,
        first_path_fraction, min_separation).

    Returns:
      `TofEstimate`; round_trip 0 and ok False with fewer than two valid hops or a first path
      at max_round_trip.
    """
    chex.assert_rank([freqs, channel, valid], 1)
    chex.assert_equal_shape([freqs, channel, valid])
    freqs = jnp.asarray(freqs, jnp.float32)
    w = valid.astype(jnp.float32)
    h = jnp.where(valid, channel, 0.0).astype(jnp.complex64)
    omega = (2.0 * jnp.pi / C) * freqs
    grid_step = cfg.max_round_trip / (cfg.candidates - 1)
    grid = grid_step * jnp.arange(cfg.candidates, dtype=jnp.float32)
    f_valid = jnp.where(valid, freqs, jnp.nan)
    span = jnp.nan_to_num(jnp.nanmax(f_valid) - jnp.nanmin(f_valid))
    resolution = C / jnp.maximum(span, 1.0)
    step = 0.25 * resolution                               # Newton steps stay inside the lobe
    mf = jnp.conj(steering(freqs, grid))                   # (N, K): E_nk = exp(+j ω_k d_n)
    top = cfg.max_round_trip
    d1 = _power_newton(omega, w * h, grid[jnp.argmax(jnp.abs(mf @ (w * h)))], step, top)
    a1 = jnp.sum(w * h * jnp.exp(1j * omega * d1)) / jnp.maximum(jnp.sum(w), 1.0)
    r1 = w * (h - a1 * steering(freqs, d1))
    d2 = _power_newton(omega, r1, grid[jnp.argmax(jnp.abs(mf @ r1))], step, cfg.max_round_trip)
    delays = jnp.stack([d1, d2])
    keep2 = jnp.abs(d2 - d1) >= cfg.min_separation * resolution
    amps = _amplitudes(freqs, w, h, delays, keep2)
    def refine(_, state):  # Gauss-Seidel: each delay on the other path's residual, then both α
        delays, amps = state
        for i in range(2):
            other = amps[1 - i] * steering(freqs, delays[1 - i])
            delays = delays.at[i].set(_power_newton(omega, w * (h - other), delays[i],
                                                    step, cfg.max_round_trip))
            keep2 = jnp.abs(delays[1] - delays[0]) >= cfg.min_separation * resolution
            amps = _amplitudes(freqs, w, h, delays, keep2)
        return delays, amps

    delays, amps = jax.lax.fori_loop(0, cfg.refine_rounds, refine, (delays, amps))
    # A second path no stronger than the noise (3σ of an amplitude over the valid hops) is
    # dropped, and the first refitted alone: the one-path fit is efficient (the bound of
    # `crlb_round_trip`) where a second path fitted to noise only adds variance.
    res = w * (h - jnp.sum(amps[:, None] * steering(freqs, delays), axis=0))
    noise = jnp.sqrt(jnp.sum(jnp.abs(res) ** 2) / jnp.maximum(jnp.sum(w) - 3.0, 1.0))
    weak = jnp.abs(amps[1]) <= 3.0 * noise / jnp.sqrt(jnp.maximum(jnp.sum(w), 1.0))
    alone = _power_newton(omega, w * h, delays[0], step, cfg.max_round_trip)
    delays = jnp.where(weak, jnp.stack([alone, delays[1]]), delays)
    amps = jnp.where(weak, _amplitudes(freqs, w, h, delays, jnp.zeros((), bool)), amps)
    mag = jnp.abs(amps)
    strong = mag >= cfg.first_path_fraction * jnp.max(mag)
    first = jnp.min(jnp.where(strong, delays, jnp.inf))
    ok = ((jnp.sum(w) >= 2) & jnp.isfinite(first) & jnp.all(jnp.isfinite(delays))
          & (first < cfg.max_round_trip))                  # a fit at the range's end failed
    return TofEstimate(round_trip=jnp.where(ok, first, 0.0),
                       delays=jnp.where(ok, delays, 0.0),
                       amplitudes=jnp.where(ok, amps, 0.0), ok=ok)


def crlb_round_trip(freqs: jax.Array, valid: jax.Array, snr: jax.Array) -> jax.Array:
    """Cramér-Rao bound (σ, m) of one path's round trip with unknown complex amplitude, from
    hops `freqs` (K,) Hz where `valid` at per-hop SNR `snr` (linear, () or (K,)):
    σ² = c² / (8π² Σ_k w_k SNR_k (f_k − f̄)²), f̄ the SNR-weighted mean frequency; with equal
    SNR, c / (2π σ_f √(2 K SNR)) (issue 17, test 1)."""
    w = valid.astype(jnp.float32) * jnp.broadcast_to(snr, freqs.shape)
    f_bar = jnp.sum(w * freqs) / jnp.maximum(jnp.sum(w), _EPS)
    info = 8.0 * jnp.pi**2 * jnp.sum(w * (freqs - f_bar) ** 2) / C**2
    return 1.0 / jnp.sqrt(jnp.maximum(info, _EPS))


def crlb_position(tag: jax.Array, tx: jax.Array, rx: jax.Array, sigma: jax.Array,
                  valid: jax.Array) -> jax.Array:
    """(3,) Cramér-Rao bound (σ per axis, m) of the tag position from bistatic round trips
    ‖p − tx_i‖ + ‖p − rx_i‖ (N readings, `tx`, `rx` (N, 3)) with independent errors of σ_i
    (N,) where `valid`: the diagonal of (Jᵀ Σ⁻¹ J)⁻¹, J_i = unit(p − tx_i) + unit(p − rx_i),
    the geometry of the final vantage points (inf along an axis they leave unconstrained)."""
    chex.assert_shape([tag], (3,))
    u_tx = tag - tx
    u_rx = tag - rx
    jac = (u_tx / jnp.maximum(jnp.linalg.norm(u_tx, axis=-1, keepdims=True), _EPS)
           + u_rx / jnp.maximum(jnp.linalg.norm(u_rx, axis=-1, keepdims=True), _EPS))
    wgt = valid.astype(jnp.float32) / jnp.maximum(sigma, _EPS) ** 2
    fisher = jnp.einsum("ni,n,nj->ij", jac, wgt, jac)
    evals, evecs = jnp.linalg.eigh(fisher)
    # float32 eigenvalues are good to ~1e-7 of the largest: below 1e-6 of it an axis is
    # unconstrained (its bound > 1000x the best axis'), not merely weak
    ok = evals > 1e-6 * jnp.maximum(evals[-1], _EPS)
    share = evecs**2                                      # (axis, eigenvector)
    terms = jnp.where(ok, share / jnp.where(ok, evals, 1.0), jnp.where(share > 1e-6, jnp.inf, 0.0))
    return jnp.sqrt(jnp.sum(terms, axis=1))
