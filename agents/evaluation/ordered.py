"""Ordered multi-item retrieval with the policy and GG-CNN (envs/ordered.py):
`rfusion eval --retrieval --targets N` and `rfusion demo --targets N`.

    result = run_ordered_eval(cfg, policy_path, ggcnn_path, bank_paths, n, seed, out_dir)

Each scene's list (`choose_targets`): its designated target first, then N - 1 of its other
items drawn without replacement by `numpy.random.default_rng([seed, scene])`, in the order
drawn. Every scene runs twice with the same key: re-using the carved cloud and the valid
readings between items, and from scratch (nothing carried); item 1 is the same in both.
Writes `ordered.json` (per category: success of the whole list and of each item, picks and
travel per item, both ways) and `ordered_episodes.npz` (per scene and item).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from agents.evaluation.ordered_report import banks_text
from agents.evaluation.retrieval import GRASPING, first_scenes, grasp_planner
from agents.search.rollout import bank_episode_keys, greedy_episode, rollout_from
from envs.ordered import OrderedEnv, Search, run_ordered
from envs.scenes import EVAL_CATEGORIES, Bank
from envs.search import SearchEnv
from rfusion_jax.config import Config, with_sections
from rfusion_jax.files import repo_relative, write_atomic, write_npz_atomic

MODES = ("reuse", "scratch")
FIELDS = ("success", "picks", "attempts", "travel", "vantage_points", "carried",
          "localizations", "set_aside_known", "missed_moves")


def parse_targets(value: str) -> int:
    """The --targets value as a whole number of items, at least 1; ValueError naming it."""
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"--targets must be a whole number of items, got {value!r}") from None
    if n < 1:
        raise ValueError(f"--targets must be at least 1, got {n}")
    return n


def choose_targets(bank: Bank, i: int, n: int, seed: int, where: str = "bank") -> list[int]:
    """Scene i's ordered list of n slots: its designated target, then n - 1 of its other
    active slots drawn without replacement with `numpy.random.default_rng([seed, i])`."""
    active = [int(s) for s in np.flatnonzero(bank.active[i])]
    if n > len(active):
        raise ValueError(f"--targets {n}: scene {i} of {where} holds only {len(active)} items")
    first = int(bank.target[i])
    others = [s for s in active if s != first]
    draw = np.random.default_rng([seed, i]).choice(len(others), n - 1, replace=False)
    return [first, *(others[int(j)] for j in draw)]


def target_lists(bank_paths, n: int, seed: int, scenes: int | None = None
                 ) -> tuple[list[Bank], list[list[list[int]]]]:
    """The banks (cut to their first `scenes`) and each scene's list (`choose_targets`); a
    bank the loader refuses, one of no evaluation category or a scene of fewer than n items
    stops with its error before anything is computed."""
    from envs.scenes import load_bank
    banks = [first_scenes(load_bank(p), scenes) for p in bank_paths]
    for path, bank in zip(bank_paths, banks):
        if bank.category not in EVAL_CATEGORIES:
            raise ValueError(f"{path}: retrieval needs an evaluation bank, got "
                             f"{bank.category!r}")
    return banks, [[choose_targets(bank, i, n, seed, str(path)) for i in range(bank.num_scenes)]
                   for path, bank in zip(bank_paths, banks)]


def ordered_searcher(env: SearchEnv, policy: Callable[[jax.Array], jax.Array]) -> Search:
    """(key, task, prior) -> final `SearchState` of one greedy localization round: from a random
    start when prior is None, else from `env.resume(prior)`; each jitted once."""
    fresh = jax.jit(greedy_episode(env, policy))

    def resumed(key, task, prior):
        k_first, k_run = jax.random.split(key)
        return rollout_from(env, lambda _, obs: policy(obs), k_run,
                            *env.resume(k_first, task, prior))[0]
    resumed = jax.jit(resumed)
    return lambda k, t, prior: fresh(k, t) if prior is None else resumed(k, t, prior)


def ordered_scene(oenv: OrderedEnv, bank: Bank, i: int, targets: list[int], key, search,
                  view, plan, reuse: bool):
    """`envs.ordered.run_ordered` on scene i of `bank` for the list `targets`."""
    return run_ordered(oenv, key, bank.task(i), bank.item[i], bank.tag_pos[i],
                       bank.tag_axis[i], targets, search, view, plan, reuse=reuse)


def ordered_summary(eps: dict) -> dict:
    """{n, all_success_rate, items: [per item: success_rate, median_picks, median_travel_m,
    median_vantage_points]}, picks and travel over the item's successful episodes, and
    "median_total_picks" / "median_total_travel_m" over the scenes whose whole list
    succeeded (NaN where none did)."""
    ok = np.asarray(eps["success"], bool)                       # (S, N)
    med = lambda x, m: float(np.median(x[m])) if m.any() else float("nan")  # noqa: E731
    whole = ok.all(axis=1)
    items = [{"success_rate": float(ok[:, k].mean()),
              "median_picks": med(eps["picks"][:, k], ok[:, k]),
              "median_travel_m": med(eps["travel"][:, k], ok[:, k]),
              "median_vantage_points": med(eps["vantage_points"][:, k], ok[:, k])}
             for k in range(ok.shape[1])]
    return {"n": int(ok.shape[0]), "all_success_rate": float(whole.mean()), "items": items,
            "median_total_picks": med(eps["picks"].sum(1), whole),
            "median_total_travel_m": med(eps["travel"].sum(1), whole)}


def run_ordered_eval(cfg: Config | None, policy_path, ggcnn_path, bank_paths, n: int,
                     seed: int, out_dir, progress: Callable[[str], None] | None = None,
                     planner=None, scenes: int | None = None) -> dict:
    """The ordered retrieval of n items on every scene (or the first `scenes`) of each bank,
    re-using and from scratch; writes `ordered.json` and `ordered_episodes.npz` under
    `out_dir` and returns ordered.json's dict.

    Args:
      cfg: config whose grasp and retrieval sections replace the policy's; None: the policy's.
      policy_path: the search policy file.
      ggcnn_path: GG-CNN weights, unused with `planner`.
      bank_paths: evaluation banks (any of `envs.scenes.EVAL_CATEGORIES`); scene i of bank
        b has key fold_in(fold_in(key(seed), b), i).
      n: items per list (`choose_targets`).
      seed: seed of the keys and of the lists.
      out_dir: directory the files are written to (created).
      progress: called with one-line progress messages, or None.
      planner: (view, plan) instead of GG-CNN, or None.
      scenes: the first this many scenes of each bank; None: all.

    Returns:
      {"targets", "seed", "banks" (path, category, scenes, bank seed, generator version),
      "policy", "grasp_planner", "categories": {category: {mode: `ordered_summary`}}, "files"}.
    """
    from agents.grasping.ggcnn import load_ggcnn
    from agents.grasping.planner import grasp_intrinsics
    from agents.search.dqn import greedy_policy, load_policy
    from envs.retrieval import RetrievalEnv

    say = progress or (lambda msg: None)
    banks, lists = target_lists(bank_paths, n, seed, scenes)
    pcfg, qnet, qparams, _ = load_policy(policy_path)
    if cfg is not None:
        pcfg = with_sections(pcfg, cfg, GRASPING)
    planner_name = "given" if planner is not None else f"GG-CNN {ggcnn_path}"
    view, plan = planner or grasp_planner(pcfg, *load_ggcnn(ggcnn_path, pcfg)[:2])
    senv = SearchEnv(pcfg)
    oenv = OrderedEnv(RetrievalEnv(pcfg, grasp_intrinsics(pcfg)), senv)
    search = ordered_searcher(senv, greedy_policy(qnet, qparams))
    per_cat: dict[str, dict] = {}
    for b, (bank, chosen) in enumerate(zip(banks, lists)):
        keys = bank_episode_keys(seed, b, bank.num_scenes)
        for i, targets in enumerate(chosen):
            say(f"{bank.category}: scene {i + 1}/{len(chosen)}, {n} items in order")
            for mode in MODES:
                items, _ = ordered_scene(oenv, bank, i, targets, keys[i], search, view, plan,
                                         reuse=mode == "reuse")
                eps = per_cat.setdefault(bank.category, {}).setdefault(mode, {
                    f: [] for f in (*FIELDS, "scene", "slots")})
                for f in FIELDS:
                    eps[f].append([r[f] for r in items])
                eps["scene"].append(i)
                eps["slots"].append(targets)
    arrays = {f"{c}.{m}.{f}": np.asarray(v) for c, modes in per_cat.items()
              for m, eps in modes.items() for f, v in eps.items()}
    result = {"targets": n, "seed": seed, "policy": repo_relative(policy_path),
              "grasp_planner": planner_name,
              "banks": [{"path": repo_relative(p), "category": bk.category,
                         "scenes": len(chosen), "bank_seed": bk.header["seed"],
                         "generator_version": bk.header["generator_version"]}
                        for p, bk, chosen in zip(bank_paths, banks, lists)],
              "categories": {c: {m: ordered_summary({f: np.asarray(v) for f, v in eps.items()})
                                 for m, eps in modes.items()}
                             for c, modes in per_cat.items()}}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_npz_atomic(out / "ordered_episodes.npz", arrays)
    result["files"] = [str(out / "ordered.json"), str(out / "ordered_episodes.npz")]
    write_atomic(out / "ordered.json", (json.dumps(result, indent=2, allow_nan=True) + "\n"
                                        ).encode())
    return result


def add_ordered(out_dir, result: dict) -> None:
    """Adds the ordered retrieval's per-category numbers (`run_ordered_eval`'s "categories",
    "targets", "banks") to `out_dir/summary.json` as its "ordered_retrieval" entry, and
    re-renders `out_dir/report.md` with them."""
    from agents.evaluation.report import render_report
    from agents.evaluation.results_schema import SUMMARY_SCHEMA, read_json
    path = Path(out_dir) / "summary.json"
    summary = read_json(path, SUMMARY_SCHEMA)
    summary["ordered_retrieval"] = {k: result[k] for k in ("targets", "seed", "banks",
                                                          "categories")}
    write_atomic(path, (json.dumps(summary, indent=2, allow_nan=True) + "\n").encode())
    write_atomic(Path(out_dir) / "report.md", render_report(out_dir).encode())


def ordered_lines(result: dict) -> list[str]:
    """The printed table of `run_ordered_eval`'s result: per category, the whole list's
    success, then per item success, median picks and travel, re-using against from scratch."""
    lines = [f"ordered retrieval of {result['targets']} items (seed {result['seed']}); banks: "
             + banks_text(result["banks"])]
    for c, modes in result["categories"].items():
        r, s = modes["reuse"], modes["scratch"]
        lines.append(f"  {c:<20} n {r['n']:>3}  all {result['targets']} retrieved: "
                     f"{100 * r['all_success_rate']:.0f}% re-using, "
                     f"{100 * s['all_success_rate']:.0f}% from scratch")
        for k, (a, z) in enumerate(zip(r["items"], s["items"])):
            lines.append(f"    item {k + 1}: success {100 * a['success_rate']:.0f}% / "
                         f"{100 * z['success_rate']:.0f}%, median picks "
                         f"{a['median_picks']:.1f} / {z['median_picks']:.1f}, travel "
                         f"{a['median_travel_m']:.2f} / {z['median_travel_m']:.2f} m, "
                         f"new vantage points {a['median_vantage_points']:.0f} / "
                         f"{z['median_vantage_points']:.0f}  (re-using / from scratch)")
    return lines


def demo_ordered(cfg: Config, qnet, qparams, ggcnn_path, bank: Bank, index: int, n: int,
                 key: jax.Array, say: Callable[[str], None]) -> list[dict]:
    """`rfusion demo --targets n`: the ordered retrieval of scene `index`'s list, re-using,
    printing each item's picks, travel, carried and new readings. Returns the items."""
    from agents.grasping.ggcnn import load_ggcnn
    from agents.grasping.planner import grasp_intrinsics
    from agents.search.dqn import greedy_policy
    from envs.retrieval import RetrievalEnv
    from envs.scenes import LIBRARY

    targets = choose_targets(bank, index, n, 0, "the demo bank")
    senv = SearchEnv(cfg)
    oenv = OrderedEnv(RetrievalEnv(cfg, grasp_intrinsics(cfg)), senv)
    view, plan = grasp_planner(cfg, *load_ggcnn(ggcnn_path, cfg)[:2])
    names = [LIBRARY[int(bank.item[index][t])].name for t in targets]
    listed = ", ".join(f"the {x} (slot {t})" for x, t in zip(names, targets))
    say(f"   the list, in order: {listed}")
    items, _ = ordered_scene(oenv, bank, index, targets, key,
                             ordered_searcher(senv, greedy_policy(qnet, qparams)), view, plan,
                             reuse=True)
    for k, (name, r) in enumerate(zip(names, items)):
        how = ("already set aside: picked from there" if r["set_aside_known"] else
               f"{r['carried']} readings carried, {r['vantage_points']} new vantage points, "
               f"travel {r['travel']:.2f} m")
        say(f"   item {k + 1}, the {name}: {'retrieved' if r['success'] else 'not retrieved'} "
            f"after {r['picks']} picks ({how})")
    return items
