"""Round-trip distance from a tag's measured channel across frequencies (§6.1, [30]), through the
estimator the simulator uses (`rfusion_jax.tof.estimate_round_trip`).

A backscatter path of length d (= ‖tag − tx‖ + ‖tag − rx‖) delays the carrier by τ = d / c, so
the channel turns as h(f) ∝ exp(−j 2π f d / c). Commercial readers, and a two-state capture
whose states are not told apart, know the channel only up to its sign (its phase modulo π):
with `pi_ambiguous` the channel is squared first, h² ∝ exp(−j 2π f (2d) / c), the estimate
halved. A known system delay (cables, `hardware.range_offset`) is removed before estimating.
Repeated reads of one frequency are averaged on the complex plane. The hops are padded to a
multiple of `_PAD` with masked hops, so that a reader's varying hop set compiles one program,
not one per read (a ranger compiles it when it connects, `channel_round_trip` of two hops).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from rfusion_jax.config import Config
from rfusion_jax.tof import C, estimate_round_trip

_PAD = 64  # hops: the 10 of §6.1 and an FCC reader's 50 channels share one program
_estimate = jax.jit(estimate_round_trip, static_argnames="cfg")


def plausible(round_trip: float, hw) -> bool:
    """A measured round trip is usable: finite, positive and at most `hw.max_round_trip`
    (a negative delay or a path beyond the workspace is a failed fit, not a range)."""
    return math.isfinite(round_trip) and 0.0 < round_trip <= hw.max_round_trip


def channel_round_trip(cfg: Config, frequencies: np.ndarray, channel: np.ndarray,
                       valid: np.ndarray, pi_ambiguous: bool) -> tuple[float, int]:
    """(round trip (m), frequencies used) of a measured channel, system delay removed.

    Args:
      cfg: the config (`channel.*` of the estimator; `hardware.range_offset`, and
        `hardware.max_round_trip`, which bounds the candidate round trips).
      frequencies: (N,) Hz of each read (repeats allowed).
      channel: (N,) complex channel of each read, ∝ exp(−j 2π f d / c).
      valid: (N,) bool: reads that count.
      pi_ambiguous: the channel is known only up to its sign.

    Fewer than two distinct valid frequencies give (nan, n).
    """
    f = np.asarray(frequencies, np.float64)
    h = np.asarray(channel, np.complex128)
    if f.shape != h.shape or f.ndim != 1 or np.shape(valid) != f.shape:
        raise ValueError(f"frequencies {f.shape}, channel {h.shape} and valid "
                         f"{np.shape(valid)} must be equal 1-D")
    m = 2 if pi_ambiguous else 1
    f, h = f[np.asarray(valid, bool)], h[np.asarray(valid, bool)]
    h = (h * np.exp(2j * np.pi * f * cfg.hardware.range_offset / C)) ** m
    unique, index = np.unique(f, return_inverse=True)
    if unique.size < 2:
        return float("nan"), int(unique.size)
    mean = np.zeros(unique.size, complex)
    np.add.at(mean, index, h)
    size = _PAD * math.ceil(unique.size / _PAD)
    pad = size - unique.size
    est = _estimate(np.pad(unique, (0, pad), constant_values=unique[0]).astype(np.float32),
                    np.pad(mean, (0, pad)).astype(np.complex64),
                    np.arange(size) < unique.size,
                    cfg=dataclasses.replace(cfg.channel,
                                            max_round_trip=m * cfg.hardware.max_round_trip))
    return (float(est.round_trip) / m if bool(est.ok) else float("nan")), int(unique.size)
