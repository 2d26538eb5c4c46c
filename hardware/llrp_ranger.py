"""Phase-based ranging on an LLRP reader through sllurp (`pip install -e '.[llrp]'`).

The reader inventories with a reader-side filter (a C1G2 tag mask on the EPC bank) so that only
the target's EPC answers, hopping over its channels; every report carries the channel index,
the Impinj RF phase angle (0-4095 for 0-2π) and the peak RSSI. A `read` collects reports for
`hardware.llrp_dwell_s` and turns them into a round trip with `ranging.phase_slope_round_trip`
(π-ambiguous phases), the SNR as the median RSSI above `hardware.noise_floor_dbm`, and the
per-channel channel estimate. The 26 MHz of a UHF band makes this a coarse ranger next to the
paper's 250 MHz BladeRF sweep (bladerf_ranger.py); it serves for bring-up and where the
wideband radios are not available.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from hardware.interfaces import HardwareError, TagReading, probe
from hardware.ranging import phase_slope_round_trip
from rfusion_jax.config import Config

PHASE_UNITS = 4096  # ImpinjRFPhaseAngle: 4096 steps per turn


def reader_config(cfg: Config, epc: str) -> dict:
    """sllurp's LLRPReaderConfig dict: inventory only `epc`, report phase, RSSI, channel."""
    return {"antennas": [1], "tx_power": 0, "report_every_n_tags": 1, "report_timeout_ms": 0,
            "tag_filter_mask": [epc.lower()],
            "tag_content_selector": {"EnablePeakRSSI": True, "EnableChannelIndex": True,
                                     "EnableAntennaID": True, "EnableFirstSeenTimestamp": True},
            "impinj_extended_configuration": True, "impinj_reports": True,
            "impinj_tag_content_selector": {"EnableRFPhaseAngle": True, "EnablePeakRSSI": True,
                                            "EnableRFDopplerFrequency": False},
            "frequencies": {"HopTableId": 1, "Channelist": [1], "Automatic": False}}


def _epc_text(value) -> str:
    return (value.decode() if isinstance(value, bytes) else str(value)).lower()


class LLRPRanger:
    """The `Ranger` Protocol on an LLRP reader (Impinj phase reports)."""

    name = "LLRP reader"

    def __init__(self, cfg: Config):
        hw = self.hw = cfg.hardware
        self.address = f"{hw.reader_host}:{hw.reader_port}"
        if not hw.epc:
            raise ValueError("hardware.epc is empty: the reader filters on the target's EPC")
        probe(self.name, hw.reader_host, hw.reader_port, hw.connect_timeout_s)
        try:
            from sllurp.llrp import LLRPReaderClient, LLRPReaderConfig
        except ImportError:
            raise ImportError("the LLRP ranger needs sllurp: pip install -e '.[llrp]'") from None
        self.epc = hw.epc.lower()
        self._lock = threading.Lock()
        self._reads: list[tuple[int, float, float]] = []  # (channel index, phase, rssi dBm)
        self._client = LLRPReaderClient(hw.reader_host, hw.reader_port,
                                        LLRPReaderConfig(reader_config(cfg, self.epc)),
                                        timeout=hw.connect_timeout_s)
        self._client.add_tag_report_callback(self._on_report)
        try:
            self._client.connect()
        except Exception as e:
            raise HardwareError(self.name, self.address, f"LLRP connect failed: {e}") from None

    def _on_report(self, _reader, reports) -> None:
        rows = []
        for r in reports:
            if _epc_text(r.get("EPC", r.get("EPC-96", b""))) != self.epc:
                continue  # the reader filters; this guards against a reader that does not
            if "ImpinjRFPhaseAngle" not in r or "ChannelIndex" not in r:
                continue
            rssi = r["ImpinjPeakRSSI"] / 100.0 if "ImpinjPeakRSSI" in r else float(
                r.get("PeakRSSI", -math.inf))
            rows.append((int(r["ChannelIndex"]),
                         2.0 * math.pi * r["ImpinjRFPhaseAngle"] / PHASE_UNITS, rssi))
        with self._lock:
            self._reads.extend(rows)

    def read(self, epc: str) -> TagReading:
        hw = self.hw
        if epc.lower() != self.epc:
            raise ValueError(f"this reader filters on EPC {self.epc}, not {epc.lower()}")
        with self._lock:
            self._reads.clear()
        time.sleep(hw.llrp_dwell_s)
        with self._lock:
            reads = np.array(self._reads, np.float64).reshape(-1, 3)
        stamp = time.monotonic()
        return reading_from_reports(hw, self.epc, reads, stamp)

    def close(self) -> None:
        try:
            self._client.disconnect(timeout=self.hw.connect_timeout_s)
        except Exception:  # closing is best effort
            pass


def reading_from_reports(hw, epc: str, reads: np.ndarray, stamp: float) -> TagReading:
    """A TagReading from (channel index, phase rad, RSSI dBm) rows of one dwell."""
    if reads.shape[0] == 0:
        return TagReading(epc, 0.0, 0.0, False, stamp)
    freqs = hw.llrp_freq_start_hz + hw.llrp_freq_step_hz * (reads[:, 0] - 1)
    round_trip, _, used = phase_slope_round_trip(freqs, reads[:, 1], pi_ambiguous=True,
                                                 offset=hw.range_offset)
    unique = np.unique(freqs)
    channel = np.array([np.mean(10 ** (reads[freqs == f, 2] / 20) * np.exp(
        1j * reads[freqs == f, 1])) for f in unique])
    snr = float(np.median(reads[:, 2]) - hw.noise_floor_dbm)
    valid = used >= hw.llrp_min_channels and math.isfinite(round_trip)
    return TagReading(epc, round_trip if valid else 0.0, snr, bool(valid), stamp, unique, channel)
