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

Both radios turn a measured channel into a reading with `channel_reading`, which keeps the
channel, the hops that counted and which radio measured it in the `TagReading`: a recording then
holds everything the estimate came from, and `rfusion replay` re-estimates every such reading
with `reestimate` under the replay's config (`hardware.session.reestimate_session`), after
`channel_problem` has checked the recorded fields.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from hardware.interfaces import TagReading
from rfusion_jax.config import Config
from rfusion_jax.tof import C, estimate_round_trip

_PAD = 64  # hops: the 10 of §6.1 and an FCC reader's 50 channels share one program
_estimate = jax.jit(estimate_round_trip, static_argnames="cfg")
# The distinct frequencies a reading of each radio needs (`TagReading.source`), from the config.
MIN_HOPS = {"llrp": lambda cfg: cfg.hardware.llrp_min_channels,
            "bladerf": lambda cfg: cfg.channel.min_hops}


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


def channel_reading(cfg: Config, source: str, epc: str, frequencies: np.ndarray,
                    channel: np.ndarray, hops: np.ndarray, snr_db: float,
                    stamp: float) -> TagReading:
    """The reading of a radio's measured channel, the one rule of both radios: the round trip
    of `channel_round_trip` over the `hops` that count (both know the channel only up to its
    sign), valid with at least `MIN_HOPS[source]` distinct frequencies and a plausible round
    trip. The reading keeps `frequencies`, `channel`, `hops` and `source`, so that a replay
    re-estimates it (`reestimate`)."""
    if source not in MIN_HOPS:
        raise ValueError(f"source must be one of {sorted(MIN_HOPS)}, got {source!r}")
    f = np.asarray(frequencies, np.float64)
    h = np.asarray(channel, np.complex128)
    hops = np.asarray(hops, bool)
    round_trip, used = channel_round_trip(cfg, f, h, hops, pi_ambiguous=True)
    valid = used >= MIN_HOPS[source](cfg) and plausible(round_trip, cfg.hardware)
    return TagReading(epc, round_trip if valid else 0.0, float(snr_db), bool(valid), stamp, f, h,
                      hops, source)


def channel_problem(reading: TagReading) -> str:
    """'' when a (recorded) reading's channel can be re-estimated, else which field is wrong
    and its value: `source` a radio of `MIN_HOPS`, `frequencies` finite and positive, `channel`
    complex and finite, `hops` bool, all three 1-D of one length. A reading of no radio
    (`source` '': a simulated ranger, or a recording older than `channel_reading`) has nothing
    to re-estimate and passes."""
    if reading.source == "":
        return ""
    if reading.source not in MIN_HOPS:
        return f"field 'source' is {reading.source!r}, expected one of {sorted(MIN_HOPS)}"
    f, h, hops = (np.asarray(x) for x in (reading.frequencies, reading.channel, reading.hops))
    if f.ndim != 1 or f.dtype.kind not in "fi":
        return f"field 'frequencies' has shape {f.shape} and dtype {f.dtype}, expected 1-D float"
    for name, x in (("channel", h), ("hops", hops)):
        if x.shape != f.shape:
            return f"field '{name}' has shape {x.shape}, expected {f.shape} like 'frequencies'"
    bad = np.flatnonzero(~np.isfinite(f) | (f <= 0))
    if bad.size:
        return (f"field 'frequencies' holds {float(f[bad[0]])!r} at hop {int(bad[0])} "
                "(finite Hz > 0 expected)")
    if h.dtype.kind != "c":
        return f"field 'channel' has dtype {h.dtype}, expected complex"
    bad = np.flatnonzero(~np.isfinite(h))
    if bad.size:
        return (f"field 'channel' holds {complex(h[bad[0]])!r} at hop {int(bad[0])} "
                "(finite expected)")
    if hops.dtype != bool:
        return f"field 'hops' has dtype {hops.dtype}, expected bool"
    return ""


def reestimate(cfg: Config, reading: TagReading) -> TagReading | None:
    """`reading` estimated again from its recorded channel under `cfg` (`channel_reading`, the
    function the radio ran); None for a reading of no radio; ValueError naming the field when
    `channel_problem` finds one."""
    why = channel_problem(reading)
    if why:
        raise ValueError(why)
    if reading.source == "":
        return None
    return channel_reading(cfg, reading.source, reading.epc, reading.frequencies,
                           reading.channel, reading.hops, reading.snr_db, reading.stamp)
