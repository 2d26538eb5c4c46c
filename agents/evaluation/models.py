"""What the ranging model changes (issue 17): the re-read fraction, the Cramér-Rao bound of the
final vantage points' geometry and the estimator's efficiency per method, the issue-5 bar per
scene category, and `report.md`'s sections that set two models' evaluations side by side.

`model_summary` and `bar_by_category` compute from the per-episode arrays of `run_eval`
(`env.info`'s "moves", "rereads", "crlb", "crlb_delta", "error", "travelled"); `model_lines`
renders from the JSON files alone (`summary.json`, `report.json`, and with `rfusion eval
--compare-model`, the same two files of the compared model's directory).
"""

from __future__ import annotations

import numpy as np

from agents.evaluation.stats import LABELS, bootstrap_ci, fmt
from agents.search.bar import ERROR_GAP_BAR, TRAVEL_RATIO_BAR

CATEGORY_GAP_BAR = 0.006  # issue 17: no single category's error gap above 0.6 cm
POOLED = "pooled"


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def efficiency(bound: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Per episode, the bound on the RMS error over the error achieved (1: the estimator did
    as well as the geometry allows an unbiased one to; inf where the error is 0)."""
    return np.where(error > 0, bound / np.where(error > 0, error, 1.0), np.inf)


def model_summary(info: dict) -> dict:
    """A method's re-reads and bound from per-episode `env.info` arrays (N, ...):
    "moves" and "rereads" (totals over episodes, moves after the start points; a re-read
    leaves the wrist where it was), "reread_fraction" (None without moves), "median_crlb_m"
    and "median_crlb_delta_m" (the bound with the model's σ and with δ / 1.645, `env.info`),
    "efficiency" and "efficiency_delta" (medians over episodes of bound / error); a value
    that is not finite (a geometry that leaves an axis free) is None."""
    moves, rereads = int(np.sum(info["moves"])), int(np.sum(info["rereads"]))
    err = info["error"]
    return {"moves": moves, "rereads": rereads,
            "reread_fraction": rereads / moves if moves else None,
            "median_crlb_m": _finite(np.median(info["crlb"])),
            "median_crlb_delta_m": _finite(np.median(info["crlb_delta"])),
            "efficiency": _finite(np.median(efficiency(info["crlb"], err))),
            "efficiency_delta": _finite(np.median(efficiency(info["crlb_delta"], err)))}


def bound_by_vantage(steps: dict) -> dict:
    """RFusion's stopping-free rollouts (`run_eval`'s steps, (N, T) arrays) at 3-13 vantage
    points, as Fig. 8: the median error beside the median bound of the vantage points so far
    (`env.info`'s "crlb", "crlb_delta"; None where not finite), so that the error after n
    vantage points reads as geometry or estimator."""
    vps = steps["vantage_points"][0]
    ns = [int(n) for n in vps if 3 <= n <= 13]
    cols = [int(np.flatnonzero(vps == n)[0]) for n in ns]
    return {"vantage_points": ns, "n": int(steps["error"].shape[0]),
            "median_error_m": [float(np.median(steps["error"][:, c])) for c in cols],
            "median_crlb_m": [_finite(np.median(steps["crlb"][:, c])) for c in cols],
            "median_crlb_delta_m": [_finite(np.median(steps["crlb_delta"][:, c]))
                                    for c in cols]}


def _median_ratio(x, y) -> float:
    return float(np.median(x) / np.median(y))


def _median_gap(x, y) -> float:
    return float(np.median(x) - np.median(y))


def bar_by_category(infos: dict, categories: np.ndarray) -> list[dict]:
    """The issue-5 bar, RFusion against the array scan on paired episodes, pooled and per
    scene category (`categories` (N,) str, episode i's bank category): n, both methods'
    median error and travel (m), the travel ratio array / RFusion and the error gap RFusion −
    array (m) of the medians with paired 95% bootstrap intervals, and "met": pooled, ratio >=
    1.9 and gap <= 0.5 cm (issue 5); a category, gap <= 0.6 cm (issue 17). [] unless both
    methods ran."""
    if "rfusion" not in infos or "array" not in infos:
        return []
    r, a = infos["rfusion"], infos["array"]
    categories = np.asarray(categories)
    rows = []
    for name in [POOLED, *dict.fromkeys(categories.tolist())]:
        sel = np.ones(len(categories), bool) if name == POOLED else categories == name
        re, rt, ae, at = r["error"][sel], r["travelled"][sel], a["error"][sel], a["travelled"][sel]
        ratio, gap = _median_ratio(at, rt), _median_gap(re, ae)
        met = (ratio >= TRAVEL_RATIO_BAR and gap <= ERROR_GAP_BAR) if name == POOLED \
            else gap <= CATEGORY_GAP_BAR
        rows.append({"category": name, "n": int(sel.sum()),
                     "rfusion_median_error_m": float(np.median(re)),
                     "array_median_error_m": float(np.median(ae)),
                     "rfusion_median_travel_m": float(np.median(rt)),
                     "array_median_travel_m": float(np.median(at)),
                     "travel_ratio": ratio, "travel_ratio_ci95": list(bootstrap_ci(
                         _median_ratio, at, rt)),
                     "error_gap_m": gap, "error_gap_ci95": list(bootstrap_ci(_median_gap, re, ae)),
                     "met": bool(met)})
    return rows


def _ci(v, ci, unit) -> str:
    return f"{fmt(v, unit)} ({fmt(ci[0], unit)} – {fmt(ci[1], unit)})"


def _eff(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def _bound(v) -> str:
    return "unbounded" if v is None else fmt(v, "cm")  # None: an axis the geometry leaves free


def _rate(r: dict) -> str:
    """The re-read fraction of a method's summary; "–" without one (no moves, or a summary
    written before re-reads were counted, which has none of `model_summary`'s keys)."""
    if "moves" not in r or r["reread_fraction"] is None:
        return "–"
    return f"{100 * r['reread_fraction']:.1f}% ({r['rereads']} of {r['moves']})"


_BAR_NOTE = ("Bar: pooled, travel ratio ≥ 1.9× at an error gap ≤ 0.5 cm (issue 5); each "
             "category, error gap ≤ 0.6 cm (issue 17). Intervals: paired 95% bootstrap.")
_BOUND_NOTE = ("Re-read: a move after the start points that leaves the wrist where it was (the "
               "action grid's centre, or a move the reach box clips to nothing). CRLB: the "
               "Cramér-Rao bound on the RMS position error from the final vantage points' "
               "antennas (tx, rx) at the true tag (`rfusion_jax/tof.py: crlb_position`), median "
               "over episodes; σ of each reading: gaussian, δ / 1.645 (outliers left out); "
               "channel, the thermal bound `crlb_round_trip` at the reading's SNR plus the hop "
               "estimate's integration gain. CRLB(δ): σ = δ / 1.645 under either model (the "
               "channel model's multipath is fitted to that δ). Efficiency: median over "
               "episodes of bound / achieved error (near 1: the geometry limits the error; "
               "near 0: the errors are not the bound's noise, e.g. multipath or bias).")


def _model_table(summary: dict) -> list[str]:
    lines = ["| method | re-reads | median CRLB | efficiency | median CRLB(δ) | "
             "efficiency(δ) | median error |", "|---|---|---|---|---|---|---|"]
    for m, r in summary["methods"].items():
        if "moves" not in r:
            continue
        lines.append(f"| {LABELS.get(m, m)} | {_rate(r)} | {_bound(r['median_crlb_m'])} | "
                     f"{_eff(r['efficiency'])} | {_bound(r['median_crlb_delta_m'])} | "
                     f"{_eff(r['efficiency_delta'])} | {fmt(r['median_error_m'], 'cm')} |")
    return lines


def _bar_table(bar: list[dict]) -> list[str]:
    lines = ["| category | n | RFusion median error | array median error | error gap (95%) | "
             "travel ratio (95%) | bar |", "|---|---|---|---|---|---|---|"]
    for b in bar:
        lines.append(f"| {b['category']} | {b['n']} | {fmt(b['rfusion_median_error_m'], 'cm')} "
                     f"| {fmt(b['array_median_error_m'], 'cm')} | "
                     f"{_ci(b['error_gap_m'], b['error_gap_ci95'], 'cm')} | "
                     f"{_ci(b['travel_ratio'], b['travel_ratio_ci95'], '×')} | "
                     f"{'met' if b['met'] else 'not met'} |")
    return lines


def model_lines(summary: dict, report: dict, compared: tuple[dict, dict] | None = None
                ) -> list[str]:
    """`report.md`'s lines on the ranging model, from `summary.json` and `report.json` (and
    `compared`, the same two files of the directory `summary["compare"]` names): re-reads and
    the bound per method, the bar per category, and with a compared model the two models side
    by side."""
    model = summary.get("rf_model", "?")
    lines = []
    if any("moves" in r for r in summary["methods"].values()):
        lines += ["", f"## Re-reads and the geometry's bound ({model} model)", "", _BOUND_NOTE,
                  "", *_model_table(summary)]
    if report.get("bar"):
        lines += ["", f"## The bar per scene category ({model} model)", "", _BAR_NOTE, "",
                  *_bar_table(report["bar"])]
    mine = report.get("bound_by_vantage")
    if compared is None:
        if mine:
            lines += ["", f"### RFusion's error against the bound by vantage points ({model} "
                      "model; no stopping rule, as Fig. 8)", "",
                      "| vantage points | median error | median CRLB(δ) | median CRLB |",
                      "|---|---|---|---|"]
            lines += [f"| {n} | {fmt(e, 'cm')} | {_bound(d)} | {_bound(b)} |" for n, e, d, b in
                      zip(mine["vantage_points"], mine["median_error_m"],
                          mine["median_crlb_delta_m"], mine["median_crlb_m"])]
        return lines
    other, other_report = compared
    where = summary["compare"]["dir"]
    cm = other.get("rf_model", summary["compare"]["model"])
    lines += ["", f"## Two ranging models: {model} beside {cm}", "",
              f"The same banks, episodes, keys and methods under `rf.model: {cm}` (policy "
              f"`{other['policy']}`, config hash `{other['config_hash']}`; its own report: "
              f"[{where}/report.md]({where}/report.md)). Each cell: {model} / {cm}.", "",
              "| method | median error | p90 error | median travel | success | re-reads | "
              "median CRLB | efficiency | median CRLB(δ) | efficiency(δ) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for m, a in summary["methods"].items():
        b = other["methods"].get(m, {})

        def pair(key, unit, a=a, b=b):
            return f"{fmt(a.get(key), unit)} / {fmt(b.get(key), unit)}"
        lines.append(f"| {LABELS.get(m, m)} | {pair('median_error_m', 'cm')} | "
                     f"{pair('p90_error_m', 'cm')} | {pair('median_travel_m', 'm')} | "
                     f"{pair('success_rate', '%')} | {_rate(a)} / {_rate(b)} | "
                     f"{_bound(a.get('median_crlb_m'))} / {_bound(b.get('median_crlb_m'))} | "
                     f"{_eff(a.get('efficiency'))} / {_eff(b.get('efficiency'))} | "
                     f"{_bound(a.get('median_crlb_delta_m'))} / "
                     f"{_bound(b.get('median_crlb_delta_m'))} | "
                     f"{_eff(a.get('efficiency_delta'))} / {_eff(b.get('efficiency_delta'))} |")
    other_bar = other_report.get("bar", [])
    theirs = {b["category"]: b for b in other_bar}
    if report.get("bar"):
        lines += ["", f"### The bar per scene category, {model} / {cm}", "", _BAR_NOTE, "",
                  f"| category | n | error gap, {model} (95%) | error gap, {cm} (95%) | "
                  f"travel ratio, {model} (95%) | travel ratio, {cm} (95%) | bar |",
                  "|---|---|---|---|---|---|---|"]
        for b in report["bar"]:
            c = theirs.get(b["category"])
            gap_c = _ci(c["error_gap_m"], c["error_gap_ci95"], "cm") if c else "–"
            ratio_c = _ci(c["travel_ratio"], c["travel_ratio_ci95"], "×") if c else "–"
            met = f"{'met' if b['met'] else 'not met'} / " + (
                ("met" if c["met"] else "not met") if c else "–")
            lines.append(f"| {b['category']} | {b['n']} | "
                         f"{_ci(b['error_gap_m'], b['error_gap_ci95'], 'cm')} | {gap_c} | "
                         f"{_ci(b['travel_ratio'], b['travel_ratio_ci95'], '×')} | {ratio_c} | "
                         f"{met} |")
    theirs_v = other_report.get("bound_by_vantage")
    if mine and theirs_v:
        lines += ["", f"### RFusion's error against the bound by vantage points, {model} / {cm} "
                  "(no stopping rule, as Fig. 8)", "",
                  "| vantage points | median error | median CRLB(δ) | median CRLB |",
                  "|---|---|---|---|"]
        at = {n: i for i, n in enumerate(theirs_v["vantage_points"])}
        for i, n in enumerate(mine["vantage_points"]):
            j = at.get(n)

            def two(key, f, i=i, j=j):
                return f"{f(mine[key][i])} / " + ("–" if j is None else f(theirs_v[key][j]))
            lines.append(f"| {n} | {two('median_error_m', lambda v: fmt(v, 'cm'))} | "
                         f"{two('median_crlb_delta_m', _bound)} | {two('median_crlb_m', _bound)} |")
    return lines
