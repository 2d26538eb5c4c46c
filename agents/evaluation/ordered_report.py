"""The report's section of the ordered multi-item retrieval (§2; `agents.evaluation.ordered`),
rendered from summary.json's "ordered_retrieval" by `agents.evaluation.report.render_report`."""

from __future__ import annotations

import numpy as np


def banks_text(banks: list[dict]) -> str:
    """The ordered retrieval's banks (`run_ordered_eval`'s "banks") as one line: each one's
    path, category, scenes used, bank seed and generator version."""
    return ", ".join(f"{b['path']} ({b['category']}, {b['scenes']} scenes, bank seed "
                     f"{b['bank_seed']}, generator v{b['generator_version']})" for b in banks)


def ordered_report_lines(ordered: dict) -> list[str]:
    """`report.md`'s section of the ordered retrieval (summary.json's "ordered_retrieval"):
    per category and item, re-using / from scratch, success, median picks, travel and new
    vantage points."""
    n, fmt = ordered["targets"], lambda x, f: "–" if not np.isfinite(x) else f.format(x)
    both = lambda r, s, key, f: f"{fmt(r[key], f)} / {fmt(s[key], f)}"  # noqa: E731
    lines = ["", f"## Ordered retrieval of {n} items (§2)", "",
             f"Seed {ordered['seed']}; banks: {banks_text(ordered['banks'])}. Each cell: "
             "re-using the carved map and the valid readings between items / retrieving each "
             "item from scratch; picks, travel and vantage points are medians over the item's "
             "successful episodes.", "",
             "| category | scenes | whole list retrieved | item | success | picks | travel | "
             "new vantage points |", "|---|---|---|---|---|---|---|---|"]
    for c, modes in ordered["categories"].items():
        r, s = modes["reuse"], modes["scratch"]
        for k, (a, z) in enumerate(zip(r["items"], s["items"])):
            head = (f"| {c} | {r['n']} | {both(r, s, 'all_success_rate', '{:.0%}')} |"
                    if k == 0 else "| | | |")
            lines.append(f"{head} {k + 1} | {both(a, z, 'success_rate', '{:.0%}')} | "
                         f"{both(a, z, 'median_picks', '{:.1f}')} | "
                         f"{both(a, z, 'median_travel_m', '{:.2f} m')} | "
                         f"{both(a, z, 'median_vantage_points', '{:.0f}')} |")
    return lines
