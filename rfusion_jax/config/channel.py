"""The wideband backscatter channel's section of the schema (`channel.*`, issue 17): the hop
plan and sweep rule of §6.1, the paths of the channel model (`rfusion_jax.channel`) and the
time-of-flight estimator (`rfusion_jax.tof`). Used when `rf.model` is `channel`; the
estimator's keys also serve the radios (`hardware.ranging.channel_round_trip`).
"""

from __future__ import annotations

from rfusion_jax.config.fields import ConfigError, _field, _frozen, _Section


@_frozen
class ChannelConfig(_Section):
    """Wideband backscatter channel and its time-of-flight estimator (§6.1, [30])."""

    hop_start: float = _field(950e6, "first hop (Hz), §6.1", lo=0.0, lo_open=True)
    hop_stop: float = _field(1200e6, "last hop at most this (Hz), §6.1", lo=0.0, lo_open=True)
    hop_step: float = _field(27e6, "hop step (Hz), §6.1: 10 hops", lo=0.0, lo_open=True)
    max_low_hops: int = _field(10, "a sweep with more hops than this below rf.snr_threshold_db "
                               "is repeated, §6.1", lo=0)
    sweep_retries: int = _field(4, "most repeats of a sweep, §6.1", lo=0)
    integration_db: float = _field(44.8, "gain of each hop's channel estimate over the per-sample "
                                   "SNR (dB): 10 log10 of the 30,000 samples per tag state of "
                                   "a hop (hardware.bladerf_samples = 60,000, two states)",
                                   lo=0.0)
    min_hops: int = _field(3, "hops above threshold a reading needs (hardware/bladerf_ranger.py)",
                           lo=2)
    multipath_scale: float = _field(
        0.071, "FITTED ASSUMPTION: amplitude of all multipath, the table's image and the "
        "scatterers (relative to a direct path of the same length), chosen so that "
        "line-of-sight readings (channel.line_of_sight: no item in either direct path's "
        "first Fresnel zone) have a 90th-percentile round-trip error of δ = 3.5 cm "
        "(§3 fn. 1; benchmarks/fit_multipath.py)", lo=0.0)
    scatterers: int = _field(4, "items nearest the tag that scatter (a handful, issue 17)", lo=0)
    tag_delay_std: float = _field(0.005, "σ of the tag's phase delay b on what it sits on (m); "
                                  "an assumption, the paper gives none", lo=0.0)
    table_index: float = _field(1.606, "table's refractive index: chipboard εr = 2.58, ITU-R "
                                "P.2040-1 Table 3", lo=1.0)
    table_thickness: float = _field(0.025, "table top thickness (m); an assumption (25 mm "
                                    "chipboard)", lo=0.0)
    max_round_trip: float = _field(4.0, "the estimator's candidate round trips span [0, this] (m)",
                                   lo=0.0, lo_open=True)
    candidates: int = _field(200, "candidate round trips of the matched filter", lo=2)
    refine_rounds: int = _field(5, "rounds of continuous refinement of each path's delay", lo=0)
    first_path_fraction: float = _field(0.5, "first path: the earliest with at least this "
                                        "fraction of the strongest amplitude", lo=0.0, hi=1.0)
    min_separation: float = _field(0.5, "a second path closer than this many resolutions c/B "
                                   "to the first is merged into it (Rayleigh)", lo=0.0)

    def check(self):
        if self.hop_stop < self.hop_start + self.hop_step:
            raise ConfigError("hop_stop", self.hop_stop,
                              f"must leave at least two hops from hop_start {self.hop_start:g} "
                              f"in steps of {self.hop_step:g}")
