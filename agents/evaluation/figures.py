"""Figures of the retrieval evaluation: Fig. 10, Fig. 14 and Table 2 from their JSON dicts.

`save_fig10`, `save_fig14` and `save_table2` each draw one PNG and return its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs.scenes import scenario
from envs.viewer import pyplot

_LABELS = {"los_scattered": "LOS\nscattered", "los_one_pile": "LOS\n1 pile",
           "nlos_one_pile": "NLOS\n1 pile", "nlos_two_piles": "NLOS\n2 piles",
           "nlos_big_small_pile": "NLOS\nbig + small"}


def _save(fig, path) -> Path:
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_fig10(path, fig10: dict) -> Path:
    """Mean retrieval efficiency against the injected localization error, with 95% intervals
    (Fig. 10, §8.3), beside the paper's means."""
    plt = pyplot()
    ours = fig10["rfusion"]
    cms = sorted(ours, key=float)
    x = np.array([float(c) for c in cms])
    mean = np.array([ours[c]["mean_efficiency"] for c in cms])
    err = np.array([[mean[i] - ours[c]["ci95_low"], ours[c]["ci95_high"] - mean[i]]
                    for i, c in enumerate(cms)]).T
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.bar(np.arange(len(x)) - 0.18, mean, 0.36, yerr=err, capsize=4, label="ours (simulation)")
    paper = [fig10["paper_mean_efficiency"].get(c) for c in cms]
    ax.bar(np.arange(len(x)) + 0.18, [np.nan if p is None else p for p in paper], 0.36,
           label="paper (real robot)", color="tab:gray")
    ax.set_xticks(np.arange(len(x)), [f"{c} cm" for c in cms])
    ax.set_xlabel("injected localization error")
    ax.set_ylabel("mean retrieval efficiency (1 / picks)")
    ax.set_ylim(0, 1.05)
    ax.set_title("Fig. 10: retrieval efficiency vs localization error\n(LOS scenes, 95% CI)")
    ax.legend()
    return _save(fig, path)


def save_fig14(path, fig14: dict) -> Path:
    """Median picks per scenario with 10th-90th percentile bars (Fig. 14, §9.3): RFusion,
    vision-only mechanical search and the paper's medians; a dashed line splits LOS / NLOS."""
    plt = pyplot()
    cats = list(fig14["rfusion"])
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for dx, (name, label) in zip((-0.2, 0.2), (("rfusion", "RFusion (ours)"),
                                               ("vision_only", "vision-only search (ours)"))):
        rows = [fig14[name].get(c, {}) for c in cats]
        med = np.array([r.get("median_picks", np.nan) for r in rows], float)
        lo = med - np.array([r.get("p10_picks", np.nan) for r in rows], float)
        hi = np.array([r.get("p90_picks", np.nan) for r in rows], float) - med
        ax.errorbar(np.arange(len(cats)) + dx, med, yerr=[lo, hi], fmt="o", capsize=4,
                    label=label)
    paper = [fig14["paper_median_picks"].get(scenario(c)) for c in cats]  # buried: its twin
    ax.scatter(np.arange(len(cats)), [np.nan if p is None else p for p in paper], marker="x",
               color="k", label="paper median (RFusion)")
    n_los = sum(c.startswith("los") for c in cats)
    if 0 < n_los < len(cats):
        ax.axvline(n_los - 0.5, ls="--", color="gray")
    ax.set_xticks(np.arange(len(cats)), [_LABELS.get(c, c) for c in cats])
    ax.set_ylabel("picks until the target is retrieved")
    ax.set_title("Fig. 14: picks per scenario (median, 10th-90th percentile)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def save_table2(path, table2: dict) -> Path:
    """End-to-end success rate per scenario (Table 2, §9.5) beside the paper's."""
    plt = pyplot()
    ours = table2["rfusion"]
    cats = list(ours)
    fig, ax = plt.subplots(figsize=(7.5, 4))
    x = np.arange(len(cats))
    ax.bar(x - 0.18, [100 * ours[c]["success_rate"] for c in cats], 0.36,
           label="ours (simulation)")
    paper = [table2["paper_successes_of_10"].get(scenario(c)) for c in cats]
    ax.bar(x + 0.18, [np.nan if p is None else 10 * p for p in paper], 0.36, color="tab:gray",
           label="paper (10 trials each)")
    for i, c in enumerate(cats):
        ax.text(i - 0.18, 100 * ours[c]["success_rate"] + 1,
                f"{ours[c]['successes']}/{ours[c]['n']}", ha="center", fontsize=8)
    ax.set_xticks(x, [_LABELS.get(c, c) for c in cats])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 110)
    ax.set_title("Table 2: end-to-end success (abort after 3 empty grasps)")
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)
