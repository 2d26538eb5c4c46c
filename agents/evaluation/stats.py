"""Small statistics and formatting shared by the evaluation's reports (`report`, `models`):
percentile-bootstrap intervals over paired episodes, the methods' labels, and numbers rounded to
meaning."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

BOOTSTRAP_RESAMPLES = 2000
LABELS = {"rfusion": "RFusion", "array": "9-point array scan", "no_rl_vision":
          "RFusion (No RL, Vision)", "rl_no_vision": "RFusion (RL, No Vision)",
          "no_rotation": "RFusion w/o rotation", "random": "random moves"}


def bootstrap_ci(stat: Callable[..., float], *samples: np.ndarray, seed: int = 0,
                 resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float]:
    """Percentile-bootstrap 95% interval of `stat(*samples)`, resampling episodes (the same
    indices for every sample: paired trials stay paired)."""
    n = len(samples[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(resamples, n))
    values = np.array([stat(*(s[i] for s in samples)) for i in idx])
    lo, hi = np.percentile(values, [2.5, 97.5])
    return float(lo), float(hi)


def fmt(v, unit: str) -> str:
    """`v` in `unit` ("cm" from m, "m", "%" from a fraction, "picks", else "×"), rounded to
    meaning; "failed" (cm) or "–" for None or a non-finite value."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "failed" if unit == "cm" else "–"
    return {"cm": f"{100 * v:.2f} cm", "m": f"{v:.2f} m", "%": f"{100 * v:.0f}%",
            "picks": f"{v:.1f}"}.get(unit, f"{v:.2f}×")
