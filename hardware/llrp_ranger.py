"""Phase-based ranging on an LLRP reader through sllurp 3 (`pip install -e '.[llrp]'`).

The reader inventories with a reader-side filter (a C1G2 tag mask on the EPC bank) so that only
the target's EPC answers, hopping over the channels of its regulatory hop table; every report
carries the channel index, the Impinj RF phase angle (0-4095 for 0-2π), the peak RSSI and the
reader's LastSeenTimestampUTC (µs).

Channels. A report's `ChannelIndex` is a 1-based index into the reader's frequency hop table,
which is pseudo-random (an FCC reader hops 50 channels of 902.75-927.25 MHz in a scrambled
order; sllurp issues #115, #127): the frequency comes from the `FrequencyHopTable` of the
reader's capabilities (LLRP `RegulatoryCapabilities` > `UHFBandCapabilities` >
`FrequencyInformation`, frequencies in kHz), never from the index's arithmetic.

Dwell. The FCC lets a hopping reader stay at most 400 ms on a channel (47 CFR 15.247(a)(1)(i));
a read waits `hardware.llrp_channel_time_s` per channel for `hardware.llrp_min_channels` + 1
channels (a hop sequence visits distinct channels; one more covers the channel the read starts
in), at least `hardware.llrp_dwell_s`. The hop table must hold at least `llrp_min_channels`
channels, or the connection is refused. The runner's watchdog on a read adds the dwell
(`dwell_s`).

Phase calibration. Cables, the reader's own chain and the tag's reflection add a phase per
channel that is not linear in frequency. With `hardware.llrp_phase_calibration` (a JSON file
that `rfusion calibrate-llrp` writes from reads of a tag at a measured round trip) each read's
phase is corrected by its channel's offset before the fit (`calibrate_offsets`,
`apply_offsets`); a channel missing from the table is refused, naming it.

A read collects reports for the dwell and turns them into a reading with
`ranging.channel_reading` (the simulator's estimator, on π-ambiguous phases), the SNR as
the median RSSI above `hardware.noise_floor_dbm`; the reading keeps every read's channel, so
that a replay re-estimates it. A round trip outside (0, `hardware.max_round_trip`] is refused
(`ranging.plausible`). The
reading's stamp is the newest report's reader timestamp on this host's `time.monotonic()`
(`DeviceClock`: a report the reader delivers late shows its age); with nothing read, the end
of the dwell. The connection fails if inventory has not started within
`hardware.connect_timeout_s`. The 26 MHz of a UHF band makes this a coarse ranger next to the
paper's 250 MHz sweep; it serves for bring-up and where wideband radios are not available.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from pathlib import Path

import numpy as np

from hardware.interfaces import DeviceClock, HardwareError, TagReading, probe
from hardware.ranging import C, channel_reading, channel_round_trip
from rfusion_jax.config import Config, HardwareConfig
from rfusion_jax.files import REPO_ROOT

PHASE_UNITS = 4096  # ImpinjRFPhaseAngle: 4096 steps per turn
HOP_TABLE_ID = 1    # the hop table inventoried (LLRP RFTransmitter.HopTableId)


def reader_config(epc: str) -> dict:
    """sllurp's LLRPReaderConfig dict: inventory only `epc`, report phase, RSSI, channel and
    the reader's timestamp."""
    return {"antennas": [1], "tx_power": 0, "report_every_n_tags": 1, "report_timeout_ms": 0,
            "tag_filter_mask": [epc.lower()],
            "tag_content_selector": {"EnablePeakRSSI": True, "EnableChannelIndex": True,
                                     "EnableAntennaID": True, "EnableLastSeenTimestamp": True},
            "impinj_extended_configuration": True, "impinj_reports": True,
            "impinj_tag_content_selector": {"EnableRFPhaseAngle": True, "EnablePeakRSSI": True,
                                            "EnableRFDopplerFrequency": False},
            "frequencies": {"HopTableId": HOP_TABLE_ID, "Automatic": False}}


def hop_table(capabilities: dict, table_id: int = HOP_TABLE_ID) -> np.ndarray:
    """(N,) Hz of hop table `table_id` in the reader's capabilities (sllurp's decoded
    GET_READER_CAPABILITIES_RESPONSE), in the table's (channel index) order."""
    try:
        info = capabilities["RegulatoryCapabilities"]["UHFBandCapabilities"][
            "FrequencyInformation"]
    except (KeyError, TypeError):
        raise ValueError("the reader's capabilities have no RegulatoryCapabilities."
                         "UHFBandCapabilities.FrequencyInformation") from None
    tables = info.get("FrequencyHopTable", [])
    tables = [tables] if isinstance(tables, dict) else tables
    for t in tables:
        if t.get("HopTableId") == table_id:
            return np.asarray(t.get("Frequency", []), np.float64) * 1e3  # LLRP: kHz
    raise ValueError(f"the reader has no FrequencyHopTable with HopTableId {table_id} "
                     f"(it lists {[t.get('HopTableId') for t in tables]}); a fixed-frequency "
                     "reader cannot range by phase slope")


def dwell_seconds(hw: HardwareConfig) -> float:
    """How long one read collects: `llrp_min_channels` + 1 channels of the longest channel
    time a hopping reader may use (module docstring), at least `llrp_dwell_s`."""
    return max(hw.llrp_dwell_s, (hw.llrp_min_channels + 1) * hw.llrp_channel_time_s)


def calibrate_offsets(freqs: np.ndarray, phases: np.ndarray, round_trip: float
                      ) -> dict[float, float]:
    """{frequency Hz: offset rad} of the doubled phase 2φ on each channel, from reads of a tag
    at a measured `round_trip` (m): the circular mean of 2φ − 4π f d / c (π-ambiguous reads,
    `ranging.channel_round_trip`)."""
    f, phi = np.asarray(freqs, np.float64), np.asarray(phases, np.float64)
    out = {}
    for u in np.unique(f):
        z = np.exp(1j * (2.0 * phi[f == u] - 4.0 * np.pi * u * round_trip / C))
        out[float(u)] = float(np.angle(z.mean()))
    return out


def apply_offsets(freqs: np.ndarray, phases: np.ndarray, offsets: dict[float, float]
                  ) -> np.ndarray:
    """The phases with each channel's calibrated offset of 2φ removed (half of it from φ)."""
    missing = sorted({float(f) for f in freqs} - set(offsets))
    if missing:
        raise ValueError(f"no phase offset for {missing[0] / 1e6:.3f} MHz in the calibration "
                         "table; recalibrate (rfusion calibrate-llrp)")
    return np.asarray(phases) - 0.5 * np.array([offsets[float(f)] for f in freqs])


def load_offsets(path: str) -> dict[float, float] | None:
    """The calibration table of `hardware.llrp_phase_calibration` (None when it is empty)."""
    if not path:
        return None
    file = REPO_ROOT / path
    try:
        data = json.loads(file.read_text())
        return {float(k): float(v) for k, v in data["offsets_rad"].items()}
    except FileNotFoundError:
        raise ValueError(f"hardware.llrp_phase_calibration: no such file {file}") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
        raise ValueError(f"hardware.llrp_phase_calibration: {file} is not a table written by "
                         "rfusion calibrate-llrp (field 'offsets_rad')") from None


def _epc_text(value) -> str:
    return (value.decode() if isinstance(value, bytes) else str(value)).lower()


class LLRPRanger:
    """The `Ranger` Protocol on an LLRP reader (Impinj phase reports)."""

    name = "LLRP reader"

    def __init__(self, cfg: Config):
        self.cfg = cfg
        hw = self.hw = cfg.hardware
        self.address = f"{hw.reader_host}:{hw.reader_port}"
        if not hw.epc:
            raise ValueError("hardware.epc is empty: the reader filters on the target's EPC")
        self.offsets = load_offsets(hw.llrp_phase_calibration)
        probe(self.name, hw.reader_host, hw.reader_port, hw.connect_timeout_s)
        try:
            from sllurp.llrp import LLRPReaderClient, LLRPReaderConfig, LLRPReaderState
        except ImportError:
            raise ImportError("the LLRP ranger needs sllurp: pip install -e '.[llrp]'") from None
        self.epc = hw.epc.lower()
        self.dwell_s = dwell_seconds(hw)
        self._lock = threading.Lock()
        self._reads: list[tuple[int, float, float, float]] = []  # channel, phase, dBm, µs
        self._clock = DeviceClock()  # the reader's LastSeenTimestampUTC on this host's clock
        inventorying = threading.Event()
        self._client = LLRPReaderClient(hw.reader_host, hw.reader_port,
                                        LLRPReaderConfig(reader_config(self.epc)),
                                        timeout=hw.connect_timeout_s)
        self._client.add_tag_report_callback(self._on_report)
        self._client.add_state_callback(LLRPReaderState.STATE_INVENTORYING,
                                        lambda *_: inventorying.set())
        try:
            self._client.connect()
        except Exception as e:
            raise HardwareError(self.name, self.address, f"LLRP connect failed: {e}") from None
        if not inventorying.wait(hw.connect_timeout_s):
            self.close()
            raise HardwareError(self.name, self.address, f"inventory did not start within "
                                f"{hw.connect_timeout_s:g} s (reader state "
                                f"{getattr(self._client.llrp, 'state', '?')}); check the "
                                "antenna on port 1 and that no other client holds the reader")
        try:
            self.table = hop_table(self._client.llrp.capabilities)
        except ValueError as e:
            self.close()
            raise HardwareError(self.name, self.address, str(e)) from None
        if self.table.size < hw.llrp_min_channels:
            self.close()
            raise HardwareError(self.name, self.address, f"hop table {HOP_TABLE_ID} has "
                                f"{self.table.size} channels, hardware.llrp_min_channels needs "
                                f"{hw.llrp_min_channels}")
        # Compile the estimator now (one program for any hop set), not on the first read.
        channel_round_trip(cfg, self.table[:2], np.ones(2, complex), np.ones(2, bool), True)

    def _on_report(self, _reader, reports) -> None:
        rows = []
        for r in reports:
            if _epc_text(r.get("EPC", r.get("EPC-96", b""))) != self.epc:
                continue  # the reader filters; this guards against a reader that does not
            if not {"ImpinjRFPhaseAngle", "ChannelIndex", "LastSeenTimestampUTC"} <= set(r):
                continue
            rssi = r["ImpinjPeakRSSI"] / 100.0 if "ImpinjPeakRSSI" in r else float(
                r.get("PeakRSSI", -math.inf))
            rows.append((int(r["ChannelIndex"]),
                         2.0 * math.pi * r["ImpinjRFPhaseAngle"] / PHASE_UNITS, rssi,
                         float(r["LastSeenTimestampUTC"])))
        now = time.monotonic()
        with self._lock:
            for row in rows:
                self._clock.observe(row[3] / 1e6, now)
            self._reads.extend(rows)

    def collect(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """One dwell's reads as (frequency Hz, phase rad, RSSI dBm) arrays, uncorrected, and
        the newest one's reader timestamp on this host's clock (the dwell's end if none)."""
        with self._lock:
            self._reads.clear()
        time.sleep(self.dwell_s)
        with self._lock:
            reads = np.array(self._reads, np.float64).reshape(-1, 4)
        if reads.shape[0] == 0:
            return reads[:, 0], reads[:, 1], reads[:, 2], time.monotonic()
        index = reads[:, 0].astype(np.int64)
        bad = index[(index < 1) | (index > self.table.size)]
        if bad.size:
            raise HardwareError(self.name, self.address, f"a report's ChannelIndex is "
                                f"{int(bad[0])}, outside hop table {HOP_TABLE_ID}'s 1.."
                                f"{self.table.size}")
        with self._lock:
            stamp = self._clock.host(float(reads[:, 3].max()) / 1e6)
        return self.table[index - 1], reads[:, 1], reads[:, 2], stamp

    def read(self, epc: str) -> TagReading:
        if epc.lower() != self.epc:
            raise ValueError(f"this reader filters on EPC {self.epc}, not {epc.lower()}")
        freqs, phases, rssi, stamp = self.collect()
        if freqs.size == 0:
            return TagReading(self.epc, 0.0, 0.0, False, stamp)
        if self.offsets is not None:
            try:
                phases = apply_offsets(freqs, phases, self.offsets)
            except ValueError as e:
                raise HardwareError(self.name, self.address, str(e)) from None
        return reading_from_reports(self.cfg, self.epc, freqs, phases, rssi, stamp)

    def close(self) -> None:
        try:
            self._client.disconnect(timeout=self.hw.connect_timeout_s)
        except Exception:  # closing is best effort
            pass


def reading_from_reports(cfg: Config, epc: str, freqs: np.ndarray, phases: np.ndarray,
                         rssi: np.ndarray, stamp: float) -> TagReading:
    """A TagReading from the reads of one dwell: frequency (Hz), phase (rad, growing with the
    path: the channel is exp(−jφ)), RSSI (dBm); the round trip from
    `ranging.channel_reading`, the estimator the simulator uses, over every read. The reading
    keeps each read's channel exp(−jφ) (phases calibrated; reads weigh equally, the RSSI goes
    into the SNR only), so that a replay re-estimates it."""
    snr = float(np.median(rssi) - cfg.hardware.noise_floor_dbm)
    return channel_reading(cfg, "llrp", epc, freqs, np.exp(-1j * np.asarray(phases)),
                           np.ones(np.shape(freqs), bool), snr, stamp)


def calibrate_reader(cfg: Config, round_trip: float, out_path, dwells: int) -> tuple[Path, int]:
    """`rfusion calibrate-llrp`: `dwells` dwells of reads of the target tag held at a measured
    `round_trip` (m), uncorrected, turned into the per-channel table (`calibrate_offsets`) and
    written as JSON; returns the path and the number of channels calibrated. Every channel of
    the hop table must have been read."""
    from rfusion_jax.files import write_atomic
    ranger = LLRPRanger(dataclasses.replace(cfg, hardware=dataclasses.replace(
        cfg.hardware, llrp_phase_calibration="")))
    try:
        parts = [ranger.collect()[:2] for _ in range(dwells)]
    finally:
        ranger.close()
    freqs = np.concatenate([f for f, _ in parts])
    phases = np.concatenate([p for _, p in parts])
    unread = sorted(set(ranger.table.tolist()) - set(freqs.tolist()))
    if unread:
        raise HardwareError(ranger.name, ranger.address, f"{len(unread)} of the hop table's "
                            f"{ranger.table.size} channels were never read (first "
                            f"{unread[0] / 1e6:.3f} MHz); calibrate with more --dwells")
    offsets = calibrate_offsets(freqs, phases, round_trip)
    data = {"round_trip": round_trip, "reads": int(freqs.size),
            "offsets_rad": {f"{f:.0f}": round(o, 6) for f, o in offsets.items()}}
    out = Path(out_path)
    write_atomic(out, (json.dumps(data, indent=1) + "\n").encode())
    return out, len(offsets)
