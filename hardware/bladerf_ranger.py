"""The paper's wideband ranger on two BladeRF 2.0 micro radios (§6.1, [30]): EXPERIMENTAL, the
robot refuses it (`hardware.ranger: bladerf` stops `rfusion run` before anything connects).

The set-up: the first radio runs the EPC Gen2 reader at 910 MHz that powers and singulates the
tag (a separate Gen2 reader program, e.g. the RFind/gr-rfid implementation [30]); the second,
clocked from the first, transmits a low-power tone hopping 950-1200 MHz in 27 MHz steps, and a
receive chain captures the tag's backscatter of that tone at each hop. The tag switches between
two reflection states, so the captured tone takes two complex values; their difference is the
tag's channel at that frequency (`tag_channel`), its spread the noise. Which state is which is
not known without decoding the tag's bits, so the channel is known up to its sign, and the
round trip follows from the squared channel over the hops (`sweep_reading`,
`ranging.channel_round_trip`, the estimator the simulator uses): with 27 MHz hops that leaves
air paths up to c / (4 · 27 MHz) ≈ 2.8 m unambiguous, after the cables' delay
(`hardware.range_offset`) is removed.

Only this per-hop processing is here, tested on synthetic captures. A radio driver must solve
four problems before it can range (issue 18), and none has been shown on recorded samples:
1. libbladeRF's sync interface transmits nothing until a whole buffer is filled: a burst
   shorter than `buffer_size` must be padded (or the tone streamed continuously);
2. the clock sharing must be configured (`clock_output` on the reader radio, `clock_select`
   external on the hopper), or the radios drift apart;
3. every retune gives the local oscillators a random phase, so each hop's channel needs a
   reference (e.g. the direct leakage path, or a calibration tag) before phases can be
   compared across hops;
4. the radio that the Gen2 reader program owns cannot also be opened and retuned here: the
   capture must come from that program, or from a third receiver.
"""

from __future__ import annotations

import math

import numpy as np

from hardware.interfaces import TagReading
from hardware.ranging import channel_reading

HOP_START_HZ, HOP_STOP_HZ, HOP_STEP_HZ = 950e6, 1200e6, 27e6  # §6.1
KMEANS_ITERS = 10


def hop_frequencies() -> np.ndarray:
    """The hop plan of §6.1: 950 MHz to 1200 MHz in 27 MHz steps (10 hops)."""
    return np.arange(HOP_START_HZ, HOP_STOP_HZ + 1.0, HOP_STEP_HZ)


def tag_channel(samples: np.ndarray) -> tuple[complex, float]:
    """(channel, SNR dB) of a tag's two-state backscatter in complex baseband `samples`.

    Two-means on the complex plane, started at the samples' extremes along their principal
    axis; the channel is the difference of the two centres (up to its sign: see the module
    docstring), the noise the mean squared distance of the samples to their centre.
    """
    x = np.asarray(samples, np.complex128).ravel()
    if x.size < 4:
        raise ValueError(f"need at least 4 samples, got {x.size}")
    z = x - x.mean()
    pts = np.stack([z.real, z.imag], axis=1)
    axis = np.linalg.eigh(pts.T @ pts)[1][:, -1]
    proj = pts @ axis
    centres = np.array([x[np.argmin(proj)], x[np.argmax(proj)]])
    for _ in range(KMEANS_ITERS):
        label = np.abs(x[:, None] - centres[None, :]).argmin(axis=1)
        for k in (0, 1):
            if np.any(label == k):
                centres[k] = x[label == k].mean()
    label = np.abs(x[:, None] - centres[None, :]).argmin(axis=1)
    noise = float(np.mean(np.abs(x - centres[label]) ** 2))
    h = complex(centres[1] - centres[0])
    return h, 10.0 * math.log10(max(abs(h) ** 2, 1e-30) / max(noise, 1e-30))


def sweep_reading(cfg, epc: str, freqs: np.ndarray, channels: np.ndarray, snrs: np.ndarray,
                  snr_threshold_db: float, stamp: float) -> TagReading:
    """A TagReading from one sweep's per-hop channels (a delay τ turns the channel by
    exp(-j 2π f τ)): `ranging.channel_reading`, the simulator's estimator, over the hops
    whose SNR reaches the threshold, the channel known up to its sign; the reading keeps every
    hop's channel and which were kept."""
    good = snrs >= snr_threshold_db
    snr = float(np.median(snrs[good])) if np.any(good) else float(np.max(snrs))
    return channel_reading(cfg, "bladerf", epc, freqs, channels, good, snr, stamp)
