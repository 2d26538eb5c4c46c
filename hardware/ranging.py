"""Round-trip distance from the phase of a tag's channel across frequencies (§6.1, [30]).

A backscatter path of length d (= ‖tag − tx‖ + ‖tag − rx‖) delays the carrier by τ = d / c, so
the phase grows linearly with frequency, φ(f) = 2π f d / c + φ₀ (mod 2π), and d = c / (2π) ·
dφ/df. Commercial readers report φ only up to π (the tag's two backscatter states are not told
apart): with `pi_ambiguous` the phases are doubled first, 2φ = 4π f d / c + 2φ₀ (mod 2π),
which removes the ambiguity at the price of halving the unambiguous step between adjacent
frequencies. A known system delay (cables, `hardware.range_offset`) is removed before
unwrapping, so only the air path must respect that step. Repeated reads of one frequency are
averaged on the unit circle; the slope is the least-squares line through the unwrapped phases
in frequency order.
"""

from __future__ import annotations

import math

import numpy as np

C = 299_792_458.0  # m/s


def plausible(round_trip: float, hw) -> bool:
    """A measured round trip is usable: finite, positive and at most `hw.max_round_trip`
    (a negative slope or a path beyond the workspace is a failed fit, not a range)."""
    return math.isfinite(round_trip) and 0.0 < round_trip <= hw.max_round_trip


def phase_slope_round_trip(frequencies: np.ndarray, phases: np.ndarray, pi_ambiguous: bool,
                           offset: float = 0.0) -> tuple[float, float, int]:
    """(round trip (m), rms residual of the phase fit (rad), frequencies used).

    Args:
      frequencies: (N,) Hz of each read (repeats allowed).
      phases: (N,) rad, growing with path length, any wrapping.
      pi_ambiguous: the phases are known only modulo π (LLRP readers).
      offset: system delay as a path length (m), removed before the fit: the result is the
        air path only.

    Fewer than two distinct frequencies give (nan, nan, n).
    """
    f = np.asarray(frequencies, np.float64)
    phi = np.asarray(phases, np.float64) - 2.0 * np.pi * f * offset / C
    if f.shape != phi.shape or f.ndim != 1:
        raise ValueError(f"frequencies {f.shape} and phases {phi.shape} must be equal 1-D")
    m = 2.0 if pi_ambiguous else 1.0
    unique, index = np.unique(f, return_inverse=True)
    if unique.size < 2:
        return float("nan"), float("nan"), int(unique.size)
    mean = np.zeros(unique.size, complex)
    np.add.at(mean, index, np.exp(1j * m * phi))
    psi = np.unwrap(np.angle(mean))
    slope, intercept = np.polyfit(unique, psi, 1)
    residual = psi - (slope * unique + intercept)
    return float(C * slope / (2.0 * np.pi * m)), float(np.sqrt(np.mean(residual**2)) / m), \
        int(unique.size)
