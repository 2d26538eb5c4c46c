"""The paper's wideband ranger on two BladeRF 2.0 micro radios (§6.1, [30]).

The first radio runs the EPC Gen2 reader at 910 MHz that powers and singulates the tag (a
separate Gen2 reader program, e.g. the RFind/gr-rfid implementation [30], selecting the target's
EPC); the second, clock-synchronized to the first (its reference clock out to the second's
clock in), transmits a low-power tone hopping 950-1200 MHz in 27 MHz steps, and the first's
receive chain captures the tag's backscatter of that tone at each hop. The tag switches between
two reflection states, so the captured tone takes two complex values; their difference is the
tag's channel at that frequency (`tag_channel`), its spread the noise. Which state is which is
not known without decoding the tag's bits, so the channel is known up to its sign, and the
round trip follows from the slope of its π-ambiguous phase over the hops
(`ranging.phase_slope_round_trip`): with 27 MHz hops that leaves air paths up to c / (4 · 27
MHz) ≈ 2.8 m unambiguous, after the cables' delay (`hardware.range_offset`) is removed. As in
§6.1, hops below the SNR threshold are discarded, and a sweep with more than
`hardware.bladerf_max_low_snr` of them is repeated up to `hardware.bladerf_retries` times (the
paper's "more than 10" with its 10 hops never repeats; lower it to use the rule).

Bindings: Nuand's Python bindings of libbladeRF, from Debian/Ubuntu (`sudo apt install
python3-bladerf libbladerf2`; with a venv, create it with `--system-site-packages`) or built
from the bladeRF repository (`host/libraries/libbladeRF_bindings/python`). Imported lazily.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hardware.interfaces import DeviceUnreachable, HardwareError, TagReading
from hardware.ranging import phase_slope_round_trip
from rfusion_jax.config import Config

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


def sweep_reading(hw, epc: str, freqs: np.ndarray, channels: np.ndarray, snrs: np.ndarray,
                  snr_threshold_db: float, stamp: float) -> TagReading:
    """A TagReading from one sweep's per-hop channels: the phase slope over the hops whose SNR
    reaches the threshold (a delay τ turns the channel by exp(-j 2π f τ))."""
    good = snrs >= snr_threshold_db
    round_trip, _, used = phase_slope_round_trip(freqs[good], -np.angle(channels[good]),
                                                 pi_ambiguous=True, offset=hw.range_offset)
    valid = used >= 3 and math.isfinite(round_trip)
    snr = float(np.median(snrs[good])) if np.any(good) else float(np.max(snrs))
    return TagReading(epc, round_trip if valid else 0.0, snr, bool(valid), stamp, freqs,
                      channels)


class BladeRFRanger:
    """The `Ranger` Protocol on the two-BladeRF set-up (module docstring)."""

    name = "BladeRF pair"

    def __init__(self, cfg: Config):
        hw = self.hw = cfg.hardware
        self.threshold = cfg.rf.snr_threshold_db
        self.address = f"reader {hw.bladerf_reader_serial or 'any'}, hopper " \
                       f"{hw.bladerf_hopper_serial or 'any'}"
        try:
            from bladerf import _bladerf
        except ImportError:
            raise ImportError("the BladeRF ranger needs libbladeRF's Python bindings: sudo apt "
                              "install python3-bladerf (see hardware/bladerf_ranger.py)") from None
        self._b = _bladerf
        try:
            self.reader = _bladerf.BladeRF(f"*:serial={hw.bladerf_reader_serial}"
                                           if hw.bladerf_reader_serial else None)
            self.hopper = _bladerf.BladeRF(f"*:serial={hw.bladerf_hopper_serial}"
                                           if hw.bladerf_hopper_serial else None)
        except Exception as e:
            raise DeviceUnreachable(self.name, self.address, f"cannot open both radios ({e})") \
                from None
        self.rx = self.reader.Channel(_bladerf.CHANNEL_RX(0))
        self.tx = self.hopper.Channel(_bladerf.CHANNEL_TX(0))
        for ch in (self.rx, self.tx):
            ch.sample_rate = int(hw.bladerf_sample_rate)
            ch.bandwidth = int(hw.bladerf_sample_rate / 2)
        self.reader.sync_config(layout=_bladerf.ChannelLayout.RX_X1,
                                fmt=_bladerf.Format.SC16_Q11, num_buffers=16, buffer_size=8192,
                                num_transfers=8, stream_timeout=int(1000 * hw.call_timeout_s))
        self.hopper.sync_config(layout=_bladerf.ChannelLayout.TX_X1,
                                fmt=_bladerf.Format.SC16_Q11, num_buffers=16, buffer_size=8192,
                                num_transfers=8, stream_timeout=int(1000 * hw.call_timeout_s))
        self.rx.enable = self.tx.enable = True

    def _capture(self, freq: float) -> np.ndarray:
        """Tunes both radios to `freq` and captures `bladerf_samples` complex samples."""
        n = self.hw.bladerf_samples
        self.tx.frequency = self.rx.frequency = int(freq)
        tone = np.full(8192, 2047 // 8, np.int16)  # I at 1/8 scale, Q 0: a low-power carrier
        tone[1::2] = 0
        self.hopper.sync_tx(tone.tobytes(), len(tone) // 2)
        buf = bytearray(4 * n)
        self.reader.sync_rx(buf, n)
        iq = np.frombuffer(bytes(buf), np.int16).astype(np.float64) / 2048.0
        return iq[0::2] + 1j * iq[1::2]

    def read(self, epc: str) -> TagReading:
        hw, freqs = self.hw, hop_frequencies()
        for _ in range(hw.bladerf_retries + 1):
            try:
                est = [tag_channel(self._capture(f)) for f in freqs]
            except Exception as e:
                raise HardwareError(self.name, self.address, f"capture failed: {e}") from None
            channels = np.array([h for h, _ in est])
            snrs = np.array([s for _, s in est])
            if np.sum(snrs < self.threshold) <= hw.bladerf_max_low_snr:
                break
        return sweep_reading(hw, epc, freqs, channels, snrs, self.threshold, time.monotonic())

    def close(self) -> None:
        for dev in (getattr(self, "reader", None), getattr(self, "hopper", None)):
            if dev is not None:
                try:
                    dev.close()
                except Exception:  # closing is best effort
                    pass
