"""The evaluation report: the paper's §8-§9 figures and tables from per-episode results, each
as JSON (the numbers) and PNG (the plot), and `report.md` beside the paper's numbers.

Everything here is computed from the arrays `agents.evaluation.evaluate.run_eval` collects;
`report.md` is rendered from the JSON files alone (`render_report`), so it can be recomputed and
checked.

`write_report` writes everything for `run_eval` (the figures' numbers from `fig8`, `fig9`,
`fig11`, `fig12`, `fig13`, `table1` and `report_rows`; the PNGs from `plot_all`);
`add_retrieval` adds the retrieval evaluation; `read_episodes` and `read_retrieval_episodes`
read the arrays back, and `agents.evaluation.results_schema.read_json` the JSON files, refusing
a bad one with `ReportError`. The re-reads, the Cramér-Rao bound, the bar per category and a
second RF model's columns come from `agents.evaluation.models` (report.json's "bar" and
"bound_by_vantage").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.evaluation.models import bar_by_category, bound_by_vantage, model_lines
from agents.evaluation.ordered_report import ordered_report_lines
from agents.evaluation.paper import (
    FIG10_ERRORS,
    RETRIEVAL,
    SEARCH,
    STOPPING_CRITERIA,
    TAG_ORIENTATIONS_DEG,
)
from agents.evaluation.results_schema import (
    REPORT_SCHEMA,
    SUMMARY_SCHEMA,
    TABLE1_SCHEMA,
    ReportError,
    read_json,
)
from agents.evaluation.stats import BOOTSTRAP_RESAMPLES, LABELS, bootstrap_ci
from agents.evaluation.stats import fmt as _fmt
from rfusion_jax.files import read_npz, write_atomic


def read_episodes(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an `episodes.npz` (no pickle); `ReportError` naming the file when it is
    missing, corrupt or holds anything but numeric or boolean arrays."""
    path = Path(path)
    try:
        arrays = read_npz(path)
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file (run `rfusion eval` first)") from None
    except ValueError as e:
        raise ReportError(f"{path}: {e}") from None
    for k, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ReportError(f"{path}: array {k!r} has dtype {a.dtype}, expected numbers")
    return arrays


QUANTILES = np.linspace(0.0, 1.0, 101)
ABLATIONS = ("rfusion", "no_rl_vision", "rl_no_vision", "array")


def _quantiles(x: np.ndarray) -> list[float]:
    return np.quantile(x, QUANTILES).tolist()


def _spread(x: np.ndarray) -> dict:
    return {"median": float(np.median(x)), "p10": float(np.percentile(x, 10)),
            "p90": float(np.percentile(x, 90))}


def fig8(steps: dict) -> dict:
    """Error and travel against the number of vantage points used (§8.1), from RFusion's
    stopping-free rollouts."""
    vps = steps["vantage_points"][0]
    ns = [int(n) for n in vps if 3 <= n <= 13]
    cols = [int(np.flatnonzero(vps == n)[0]) for n in ns]
    err, travel = steps["error"][:, cols], steps["travelled"][:, cols]
    return {"vantage_points": ns, "n": int(err.shape[0]),
            "median_error_m": np.median(err, 0).tolist(),
            "p90_error_m": np.percentile(err, 90, 0).tolist(),
            "median_travel_m": np.median(travel, 0).tolist(),
            "p90_travel_m": np.percentile(travel, 90, 0).tolist()}


def fig9(stopped: dict) -> dict:
    """Travel and error under each stopping criterion of §8.2 (`stopped[(tol, k)]`: the
    per-episode record where that rule stops RFusion)."""
    rows = []
    for tol, k in STOPPING_CRITERIA:
        r = stopped[(tol, k)]
        rows.append({"criterion": f"({100 * tol:.0f} cm, {k}×)", "tol_m": tol,
                     "consecutive": k, "travel_m": _spread(r["travelled"]),
                     "median_error_m": float(np.median(r["error"])),
                     "p90_error_m": float(np.percentile(r["error"], 90)),
                     "median_vantage_points": float(np.median(r["vantage_points"]))})
    return {"n": int(len(stopped[STOPPING_CRITERIA[0]]["error"])), "criteria": rows}


def fig11(info: dict) -> dict:
    """CDF of RFusion's error along x, y and z (§9.1)."""
    xyz = info["error_xyz"]
    return {"n": int(xyz.shape[0]), "quantiles": QUANTILES.tolist(),
            "error_m": {a: _quantiles(xyz[:, i]) for i, a in enumerate("xyz")},
            "median_error_xyz_m": np.median(xyz, 0).tolist(),
            "p90_error_xyz_m": np.percentile(xyz, 90, 0).tolist()}


def fig12(infos: dict) -> dict:
    """CDF of the travelled distance, RFusion against the array scan (§9.2a)."""
    return {"quantiles": QUANTILES.tolist(), "methods": {
        m: {"n": int(len(infos[m]["travelled"])), "travel_m": _quantiles(infos[m]["travelled"]),
            "median_travel_m": float(np.median(infos[m]["travelled"])),
            "p90_travel_m": float(np.percentile(infos[m]["travelled"], 90))}
        for m in ("rfusion", "array") if m in infos}}


def fig13(infos: dict) -> dict:
    """Medians with 10th and 90th percentiles of travel and error for RFusion, its partial
    implementations and the array scan (§9.2b)."""
    return {"methods": {m: {"n": int(len(infos[m]["error"])),
                            "travel_m": _spread(infos[m]["travelled"]),
                            "error_m": _spread(infos[m]["error"])}
                        for m in ABLATIONS if m in infos}}


def table1(oriented: dict) -> dict:
    """Median error against the tag's orientation, with and without rotation (§9.4):
    `oriented[method][degrees]` is the per-episode info. An episode fails when it ends with no
    estimate (every reading below the SNR threshold)."""
    out = {"orientations_deg": list(TAG_ORIENTATIONS_DEG), "methods": {}}
    for m, by_deg in oriented.items():
        rows = [by_deg[d] for d in TAG_ORIENTATIONS_DEG]
        ok = [r["estimate_ok"] for r in rows]
        out["methods"][m] = {
            "n": [int(len(o)) for o in ok],
            "failed_rate": [float(1 - np.mean(o)) for o in ok],
            "median_error_m": [float(np.median(r["error"][o])) if np.mean(o) >= 0.5 else None
                               for r, o in zip(rows, ok)]}
    return out


# --- report rows: ours beside the paper's, with bootstrap intervals ---------------------------

def _row(quantity, section, ours, paper, n, ci, unit="cm"):
    return {"quantity": quantity, "section": section, "ours": ours, "paper": paper,
            "ratio": (ours / paper) if (paper and ours is not None) else None, "n": n,
            "ci95": list(ci) if ci is not None else None, "unit": unit}


def _median(x) -> float:
    return float(np.median(x))


def _p90(x) -> float:
    return float(np.percentile(x, 90))


def _median_ratio(x, y) -> float:
    return _median(x) / _median(y)


def _median_gap(x, y) -> float:
    return _median(x) - _median(y)


def report_rows(infos: dict, steps: dict | None, stopped: dict | None) -> list[dict]:
    """Every number of the paper we reproduce, with ours, the ratio and a 95% interval."""
    rows = []
    med, p90, ratio = _median, _p90, _median_ratio
    if "rfusion" in infos:
        xyz = infos["rfusion"]["error_xyz"]
        for i, a in enumerate("xyz"):
            for name, f, paper in (("median", med, SEARCH["fig11"]["median_error_xyz_m"][i]),
                                   ("p90", p90, SEARCH["fig11"]["p90_error_xyz_m"][i])):
                rows.append(_row(f"RFusion {name} error in {a}", "§9.1, Fig. 11", f(xyz[:, i]),
                                 paper, len(xyz), bootstrap_ci(f, xyz[:, i])))
    for m in ("rfusion", "array"):
        if m in infos:
            t, e = infos[m]["travelled"], infos[m]["error"]
            rows.append(_row(f"{LABELS[m]} median travel", "§9.2a, Fig. 12", med(t),
                             SEARCH["fig12"][m]["median_travel_m"], len(t), bootstrap_ci(med, t),
                             "m"))
            rows.append(_row(f"{LABELS[m]} p90 travel", "§9.2a, Fig. 12", p90(t),
                             SEARCH["fig12"][m]["p90_travel_m"], len(t), bootstrap_ci(p90, t),
                             "m"))
            rows.append(_row(f"{LABELS[m]} median error", "§9.2a", med(e), SEARCH["errors"][m],
                             len(e), bootstrap_ci(med, e)))
    if "rfusion" in infos and "array" in infos:
        a, r = infos["array"], infos["rfusion"]
        rows.append(_row("travel ratio, array / RFusion (medians)", "§9.2a",
                         ratio(a["travelled"], r["travelled"]), 2.31 / 1.18, len(r["error"]),
                         bootstrap_ci(ratio, a["travelled"], r["travelled"]), "×"))
        rows.append(_row("error gap, RFusion - array (medians)", "§9.2a",
                         _median_gap(r["error"], a["error"]), 0.0118 - 0.0102, len(r["error"]),
                         bootstrap_ci(_median_gap, r["error"], a["error"])))
    for m in ("no_rl_vision", "rl_no_vision"):
        if m in infos:
            t, e = infos[m]["travelled"], infos[m]["error"]
            rows.append(_row(f"{LABELS[m]} median travel", "§9.2b, Fig. 13", med(t),
                             SEARCH["fig13"]["median_travel_m"][m], len(t), bootstrap_ci(med, t),
                             "m"))
            rows.append(_row(f"{LABELS[m]} median error", "§9.2b, Fig. 13", med(e),
                             SEARCH["fig13"]["median_error_m"].get(m), len(e),
                             bootstrap_ci(med, e)))
            rows.append(_row(f"{LABELS[m]} p90 error", "§9.2b, Fig. 13", p90(e),
                             SEARCH["fig13"]["p90_error_m"].get(m), len(e), bootstrap_ci(p90, e)))
    if steps is not None:
        vps = steps["vantage_points"][0]
        for n, stat_name, f in ((3, "median", med), (13, "median", med), (3, "p90", p90),
                                (6, "p90", p90)):
            if not np.any(vps == n):
                continue
            col = int(np.flatnonzero(vps == n)[0])
            x = steps["error"][:, col]
            rows.append(_row(f"{stat_name} error after {n} vantage points", "§8.1, Fig. 8",
                             f(x), SEARCH["fig8"][f"{stat_name}_error_m"][n], len(x),
                             bootstrap_ci(f, x)))
    if stopped is not None:
        t1, t4 = stopped[(0.01, 2)]["travelled"], stopped[(0.04, 2)]["travelled"]
        rows.append(_row("travel ratio, (1 cm, 2×) / (4 cm, 2×)", "§8.2, Fig. 9",
                         ratio(t1, t4), SEARCH["fig9"]["travel_ratio_1cm_over_4cm_2x"], len(t1),
                         bootstrap_ci(ratio, t1, t4), "×"))
    return rows


# --- rendering -----------------------------------------------------------------------------------



def _retrieval_source(summary: dict) -> list[str]:
    """The report's line on where its retrieval rows come from, when the summary says."""
    src = summary.get("retrieval_source")
    if not src:
        return []
    return [f"Retrieval rows (§8.3, §9.3, §9.5): commit `{src['commit'] or 'unknown'}`, policy "
            f"`{src['policy']}`, seed {src['seed']}; "
            "banks: " + ", ".join(f"{b['path']}: {b['category']} ({b['scenes']} scenes, bank "
                                  f"seed {b['bank_seed']}, generator v{b['generator_version']})"
                                  for b in src["banks"]) + ".", ""]


def render_report(out_dir) -> str:
    """`report.md` from the JSON files in `out_dir` (summary, report rows, Table 1)."""
    out = Path(out_dir)
    summary = read_json(out / "summary.json", SUMMARY_SCHEMA)
    report = read_json(out / "report.json", REPORT_SCHEMA)
    rows = report["rows"]
    lines = ["# RFusion in simulation: our numbers beside the paper's", "",
             f"Commit `{summary['commit'] or 'unknown'}`, config hash `{summary['config_hash']}`, "
             f"seed {summary['seed']}; banks: "
             + ", ".join(f"{b.get('path', '?')}: {b['category']} ({b['scenes']} scenes, bank "
                         f"seed {b.get('seed', '?')}, generator v{b['generator_version']})"
                         for b in summary["bank"]) + ".", "",
             *_retrieval_source(summary),
             "Every number is recomputed from the JSON files beside this one "
             "(`agents/evaluation/report.py: render_report`); intervals are percentile-bootstrap "
             f"95% intervals over episodes ({BOOTSTRAP_RESAMPLES} resamples, paired where two "
             "methods are compared). Ratio = ours / paper.", "",
             "## Methods", "",
             "| method | n | median error | p90 error | median travel | p90 travel | "
             "vantage points | success |", "|---|---|---|---|---|---|---|---|"]
    for m, r in summary["methods"].items():
        lines.append(f"| {LABELS.get(m, m)} | {r['n']} | {_fmt(r['median_error_m'], 'cm')} | "
                     f"{_fmt(r['p90_error_m'], 'cm')} | {_fmt(r['median_travel_m'], 'm')} | "
                     f"{_fmt(r['p90_travel_m'], 'm')} | {r['median_vantage_points']:.0f} | "
                     f"{100 * r['success_rate']:.0f}% |")
    lines += ["", "## Against the paper", "",
              "| quantity | section | ours | 95% interval | paper | ratio | n |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = (f"{_fmt(r['ci95'][0], r['unit'])} – {_fmt(r['ci95'][1], r['unit'])}"
              if r["ci95"] else "–")
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "–"
        paper = _fmt(r["paper"], r["unit"]) if r["paper"] is not None else "–"
        lines.append(f"| {r['quantity']} | {r['section']} | {_fmt(r['ours'], r['unit'])} | "
                     f"{ci} | {paper} | {ratio} | {r['n']} |")
    t1_path = out / "table1.json"
    if t1_path.exists():
        t1 = read_json(t1_path, TABLE1_SCHEMA)
        degs = t1["orientations_deg"]
        lines += ["", "## Table 1: median error against tag orientation (§9.4)", "",
                  "| | " + " | ".join(f"{d}°" for d in degs) + " |",
                  "|---" * (len(degs) + 1) + "|"]
        for m, r in t1["methods"].items():
            cells = [f"{_fmt(e, 'cm')} ({100 * f:.0f}% failed)"
                     for e, f in zip(r["median_error_m"], r["failed_rate"])]
            lines.append(f"| {LABELS.get(m, m)} (n = {r['n'][0]} each) | " + " | ".join(cells)
                         + " |")
            paper = SEARCH["table1"].get(m)
            if paper:
                lines.append(f"| paper: {LABELS.get(m, m)} | "
                             + " | ".join(_fmt(p, "cm") for p in paper) + " |")
    compare = summary.get("compare")
    compared = None if not compare else (
        read_json(out / compare["dir"] / "summary.json", SUMMARY_SCHEMA),
        read_json(out / compare["dir"] / "report.json", REPORT_SCHEMA))
    lines += model_lines(summary, report, compared)
    if "ordered_retrieval" in summary:
        lines += ordered_report_lines(summary["ordered_retrieval"])
    figures = sorted(str(p.relative_to(out)) for p in [*out.glob("*.png"),
                                                        *out.glob("retrieval/*.png")])
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def plot_all(out_dir) -> list[Path]:
    """One PNG per figure JSON present in `out_dir`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, written = Path(out_dir), []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        written.append(out / name)

    def load(name):
        p = out / f"{name}.json"
        return json.loads(p.read_text()) if p.exists() else None

    if (d := load("fig8")) is not None:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        for a, key, unit, scale in ((ax[0], "error", "cm", 100), (ax[1], "travel", "m", 1)):
            a.plot(d["vantage_points"], scale * np.array(d[f"median_{key}_m"]), "r-o",
                   label="median")
            a.plot(d["vantage_points"], scale * np.array(d[f"p90_{key}_m"]), "m:s",
                   label="90th percentile")
            a.set(xlabel="vantage points", ylabel=f"{key} ({unit})")
            a.legend()
        ax[0].set_title(f"Fig. 8a: localization error (n = {d['n']})")
        ax[1].set_title("Fig. 8b: travelled distance")
        save(fig, "fig8.png")
    if (d := load("fig9")) is not None:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        c = d["criteria"]
        med = np.array([r["travel_m"]["median"] for r in c])
        lo = med - np.array([r["travel_m"]["p10"] for r in c])
        hi = np.array([r["travel_m"]["p90"] for r in c]) - med
        ax.bar([r["criterion"] for r in c], med, yerr=[lo, hi], capsize=4, color="tab:purple")
        for i, r in enumerate(c):
            ax.text(i, 0.05, f"{100 * r['median_error_m']:.1f} cm", ha="center", color="w",
                    fontsize=8)
        ax.set(ylabel="travelled distance (m)",
               title=f"Fig. 9: stopping criteria (n = {d['n']}; labels: median error)")
        save(fig, "fig9.png")
    if (d := load("fig11")) is not None:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for a in "xyz":
            ax.plot(100 * np.array(d["error_m"][a]), d["quantiles"], label=a)
        ax.set(xlabel="error (cm)", ylabel="CDF", xlim=(0, None),
               title=f"Fig. 11: RFusion error per axis (n = {d['n']})")
        ax.legend()
        save(fig, "fig11.png")
    if (d := load("fig12")) is not None:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for m, r in d["methods"].items():
            ax.plot(r["travel_m"], d["quantiles"], label=f"{LABELS[m]} (n = {r['n']})")
        ax.set(xlabel="travelled distance (m)", ylabel="CDF", title="Fig. 12: travel")
        ax.legend()
        save(fig, "fig12.png")
    if (d := load("fig13")) is not None:
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        names = list(d["methods"])
        for a, key, scale, unit in ((ax[0], "travel_m", 1, "m"), (ax[1], "error_m", 100, "cm")):
            s = [d["methods"][m][key] for m in names]
            med = scale * np.array([x["median"] for x in s])
            err = [med - scale * np.array([x["p10"] for x in s]),
                   scale * np.array([x["p90"] for x in s]) - med]
            a.bar([LABELS[m].replace(" (", "\n(") for m in names], med, yerr=err, capsize=4,
                  color="tab:purple")
            a.set(ylabel=f"{key.split('_')[0]} ({unit})")
            a.tick_params(axis="x", labelsize=7)
        ax[0].set_title("Fig. 13a: travel (median, 10th-90th)")
        ax[1].set_title("Fig. 13b: localization error")
        save(fig, "fig13.png")
    if (d := load("table1")) is not None:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        w = 10
        for i, (m, r) in enumerate(d["methods"].items()):
            e = [100 * v if v is not None else np.nan for v in r["median_error_m"]]
            ax.bar(np.array(d["orientations_deg"]) + (i - 0.5) * w, e, width=w,
                   label=LABELS.get(m, m))
        ax.set(xlabel="tag orientation (°)", ylabel="median error (cm)",
               xticks=d["orientations_deg"],
               title="Table 1: error vs tag orientation (gaps: failed)")
        ax.legend()
        save(fig, "table1.png")
    return written


def write_report(out_dir, infos: dict, steps: dict | None, stopped: dict | None,
                 oriented: dict | None, categories: np.ndarray | None = None) -> dict:
    """Every figure's JSON and PNG, `report.json` and `report.md` under `out_dir`; returns
    the figures' JSON by name.

    Args:
      out_dir: directory the files are written to.
      infos: {method: per-episode `env.info` arrays (N, ...)} from `run_eval`.
      steps: RFusion's stopping-free rollouts, per-episode arrays (N, T, ...) (Fig. 8), or None.
      stopped: {(tol m, consecutive): per-episode record where that §8.2 rule stops} (Fig. 9),
        or None.
      oriented: {method: {degrees: per-episode info}} of Table 1, or None.
      categories: (N,) str, each episode's scene category, for the bar per category
        (`models.bar_by_category`, report.json's "bar"), or None (no such rows).

    Returns:
      {figure name: its JSON dict} ("fig8", "fig9", "fig11", "fig12", "fig13", "table1" where
      their inputs are given).
    """
    out = Path(out_dir)
    figures = {}
    if steps is not None:
        figures["fig8"] = fig8(steps)
    if stopped is not None:
        figures["fig9"] = fig9(stopped)
    if "rfusion" in infos:
        figures["fig11"] = fig11(infos["rfusion"])
    if "rfusion" in infos or "array" in infos:
        figures["fig12"] = fig12(infos)
    figures["fig13"] = fig13(infos)
    if oriented:
        figures["table1"] = table1(oriented)
    for name, d in figures.items():
        write_atomic(out / f"{name}.json", (json.dumps(d, indent=1) + "\n").encode())
    bar = [] if categories is None else bar_by_category(infos, categories)
    write_atomic(out / "report.json", (json.dumps(
        {"rows": report_rows(infos, steps, stopped), "bar": bar, "bound_by_vantage": (
            bound_by_vantage(steps) if steps is not None and "crlb" in steps else None)},
        indent=1) + "\n").encode())
    plot_all(out)
    write_atomic(out / "report.md", render_report(out).encode())
    return figures


# --- retrieval (§8.3, §9.3, §9.5), from the files of `retrieval.run_retrieval_eval` ---------

def retrieval_rows(retrieval_dir) -> list[dict]:
    """Report rows for the retrieval evaluation: success and picks per scenario against
    Table 2 and Fig. 14, vision-only mechanical search against [5], Fig. 10's efficiencies."""
    from envs.scenes import EVAL_CATEGORIES, scenario

    ep = read_retrieval_episodes(Path(retrieval_dir) / "episodes.npz")
    rows = []
    for c in EVAL_CATEGORIES:
        if f"rfusion.{c}.success" not in ep:
            continue
        ok = ep[f"rfusion.{c}.success"].astype(bool)
        fig7 = scenario(c)  # a buried category beside the paper's scenario it stands for
        of_10 = RETRIEVAL["table2_successes_of_10"].get(fig7)  # None: a category of ours
        rows.append(_row(f"{c}: success rate", "§9.5, Table 2", float(ok.mean()),
                         None if of_10 is None else of_10 / 10, len(ok),
                         bootstrap_ci(np.mean, ok.astype(float)), "%"))
        for m, label, paper in (("rfusion", "RFusion", RETRIEVAL["fig14_median_picks"].get(fig7)),
                                ("vision_only", "vision-only mechanical search",  # [5]: piles
                                 RETRIEVAL["vision_only_median_picks"]
                                 if c.startswith("nlos") else None)):
            good = ep[f"{m}.{c}.success"].astype(bool)
            picks = ep[f"{m}.{c}.picks"][good].astype(float)
            ci = bootstrap_ci(np.median, picks) if len(picks) > 1 else None
            rows.append(_row(f"{c}: {label} median picks (successful episodes)",
                             "§9.3, Fig. 14", _median(picks) if len(picks) else None, paper,
                             int(good.sum()), ci, "picks"))
            rows.append(_row(f"{c}: {label} p90 picks (successful episodes)", "§9.3, Fig. 14",
                             _p90(picks) if len(picks) else None, None, int(good.sum()),
                             bootstrap_ci(_p90, picks) if len(picks) > 1 else None, "picks"))
        v = ep[f"vision_only.{c}.success"].astype(float)   # the baseline on the same scenes
        rows.append(_row(f"{c}: vision-only mechanical search success rate", "§9.5, Table 2",
                         float(v.mean()), None, len(v), bootstrap_ci(np.mean, v), "%"))
    for e in FIG10_ERRORS:
        key = f"injected_{100 * e:.0f}cm.efficiency"
        if key in ep:
            x = ep[key].astype(float)
            rows.append(_row(f"mean retrieval efficiency, {100 * e:.0f} cm injected error",
                             "§8.3, Fig. 10", float(x.mean()),
                             RETRIEVAL["fig10_mean_efficiency"][f"{100 * e:.0f}"], len(x),
                             bootstrap_ci(np.mean, x), "%"))
    return rows


def read_retrieval_episodes(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of the retrieval evaluation's `episodes.npz`, checked: each category's
    `rfusion` and `vision_only` groups hold matching `success` and `picks` arrays, each
    injected-error group an `efficiency` array; `ReportError` naming the file otherwise."""
    from envs.scenes import EVAL_CATEGORIES
    ep = read_episodes(path)
    groups = {f"{m}.{c}": ("success", "picks") for c in EVAL_CATEGORIES
              if f"rfusion.{c}.success" in ep for m in ("rfusion", "vision_only")}
    groups.update({f"injected_{100 * e:.0f}cm": ("efficiency",) for e in FIG10_ERRORS
                   if f"injected_{100 * e:.0f}cm.efficiency" in ep})
    why = _episodes_problem(ep, groups) if groups else "holds no retrieval episodes"
    if why:
        raise ReportError(f"{path}: {why}")
    return ep


def _episodes_problem(ep: dict[str, np.ndarray], groups: dict[str, tuple[str, ...]]) -> str:
    """'' when each group of episodes holds its named arrays, 1-D and of one non-zero length,
    else what is wrong."""
    for g, fields in groups.items():
        arrays = [ep.get(f"{g}.{k}") for k in fields]
        if any(a is None for a in arrays):
            return f"group {g!r} lacks one of its arrays {list(fields)}"
        if {a.shape for a in arrays} != {arrays[0].shape} or arrays[0].ndim != 1 \
                or not len(arrays[0]):
            return f"group {g!r}: arrays of shapes {[a.shape for a in arrays]}, expected one " \
                   f"length of episodes"
    return ""


def add_retrieval(out_dir, retrieval: dict) -> None:
    """Adds the retrieval evaluation (its files under `out_dir/retrieval`) to `summary.json`
    (the "retrieval" entry: per category n, success rate, median and p90 picks, and the same
    of the vision-only baseline on the same scenes; "retrieval_source": its commit, seed,
    banks and policy, which the report states), `report.json` and `report.md`."""
    out = Path(out_dir)
    summary = read_json(out / "summary.json", SUMMARY_SCHEMA)
    finite = lambda v: v if np.isfinite(v) else None  # noqa: E731  (no picks: nothing succeeded)
    keys = ("n", "success_rate", "median_picks", "p90_picks")
    summary["retrieval"] = {c: {**{k: finite(r[k]) for k in keys}, "vision_only": {
        k: finite(retrieval["fig14"]["vision_only"][c][k]) for k in keys}}
        for c, r in retrieval["fig14"]["rfusion"].items()}
    summary["retrieval_source"] = {k: retrieval[k] for k in ("commit", "seed", "banks", "policy")}
    write_atomic(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    report = read_json(out / "report.json", REPORT_SCHEMA)
    report["rows"] = [r for r in report["rows"] if not r["section"].startswith(
        ("§9.5", "§9.3", "§8.3"))] + retrieval_rows(out / "retrieval")
    write_atomic(out / "report.json", (json.dumps(report, indent=1) + "\n").encode())
    write_atomic(out / "report.md", render_report(out).encode())
