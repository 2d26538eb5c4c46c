"""Retrieval evaluation (§8.3, §9.3, §9.5): the search policy, the grasp planner and the
retrieval loop (envs/retrieval.py) composed per episode, and the figures built on them.

    result = run_retrieval_eval(cfg, policy_path, ggcnn_path, bank_paths, seed, out_dir)

writes `fig10`, `fig14` and `table2` (.json and .png) under `out_dir` and returns the
"retrieval" dict: Fig. 10 (retrieval efficiency against an injected localization error of 1,
2, 4 and 8 cm around the tag, on the LOS banks, §8.3), Fig. 14 (picks per scenario: median with
10th and 90th percentiles, §9.3) and Table 2 (success per scenario, §9.5), each beside the
vision-only mechanical-search baseline (§9.3, [5]) and the paper's numbers.

Every episode is a function of (seed, bank position, episode index): episode i of bank b uses
fold_in(fold_in(key(seed), b), i) for the localization (as `agents.search.rollout.evaluate` does)
and for the retrieval, so methods share scenes, start poses and noise.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from agents.evaluation.paper import FIG10_ERRORS, RETRIEVAL
from agents.search.rollout import bank_episode_keys, greedy_episode
from envs.retrieval import (
    NO_ITEM,
    Localize,
    Plan,
    RetrievalEnv,
    View,
    episode_metrics,
    run_mechanical_search,
    run_retrieval,
)
from envs.scenes import EVAL_CATEGORIES, Bank
from envs.search import SearchEnv
from rfusion_jax.config import Config, with_sections
from rfusion_jax.files import git_commit, repo_relative, write_atomic, write_npz_atomic

# The config sections of grasping and the retrieval loop: not the search policy's (it never
# sees them), so they come from the config in use rather than the policy file's header.
GRASPING = ("grasp", "retrieval")


def policy_localizer(env: SearchEnv, policy: Callable[[jax.Array], jax.Array]) -> Localize:
    """One localization round with the greedy policy, (key, task) -> estimate (3,), jitted
    once for the first round and every re-localization alike."""
    episode = greedy_episode(env, policy)
    one = jax.jit(lambda k, t: episode(k, t).estimate)
    return lambda k, t: np.asarray(one(k, jax.tree.map(jnp.asarray, t)))


def localization_tracer(env: SearchEnv, policy: Callable[[jax.Array], jax.Array]):
    """(key, task) -> (final state, trace): one localization round step by step with the keys
    of `agents.search.rollout.rollout` (so it ends where run_policy does), and per vantage point the
    wrist, the reading, the candidates left (Eq. 2 on the carved cloud) and the estimate.
    Reset, step and policy are jitted once for every call."""
    reset, policy = jax.jit(env.reset), jax.jit(policy)
    step = jax.jit(lambda k, s, a: env.step(k, s, a)[:2])
    candidates = jax.jit(lambda s: jnp.sum(env.candidates(s)))

    def record(s):
        t = int(s.t) - 1
        return {"wrist": np.asarray(s.wrists[t]), "round_trip": float(s.round_trip[t]),
                "valid": bool(s.valid[t]), "candidates": int(candidates(s)),
                "estimate": np.asarray(s.estimate), "estimate_ok": bool(s.estimate_ok)}

    def trace(key, task):
        k_reset, k_run = jax.random.split(key)
        state, obs = reset(k_reset, task)
        steps = [record(state)]
        cfg = env.cfg.env
        for k in jax.random.split(k_run, cfg.max_vantage_points - cfg.start_points):
            if bool(state.done):
                break
            _, k_step = jax.random.split(k)
            state, obs = step(k_step, state, policy(obs))
            steps.append(record(state))
        return state, steps
    return trace


def grasp_planner(cfg: Config, network, params) -> tuple[View, Plan]:
    """(view, plan): the grasping view above an aim point and GG-CNN with the RF attention
    mask, away from the grasps that just failed (agents/grasping/planner.py), both jitted once: the
    `avoid` buffer has the fixed shape of `envs.retrieval.RetrievalState`'s."""
    from agents.grasping.planner import grasp_camera_pose, plan_grasp
    view = jax.jit(lambda aim: grasp_camera_pose(cfg, aim))
    plan = jax.jit(lambda depth, cam_pos, cam_rot, aim, avoid: plan_grasp(
        network, params, cfg, depth, cam_pos, cam_rot, aim, avoid=avoid))
    return ((lambda aim: view(jnp.asarray(aim, jnp.float32))),
            (lambda d, p, r, a, avoid: plan(
                jnp.asarray(d), jnp.asarray(p), jnp.asarray(r), jnp.asarray(a, jnp.float32),
                (jnp.asarray(avoid[0], jnp.float32), jnp.asarray(avoid[1], bool)))))


def _stack(rows: list[dict]) -> dict:
    return {k: np.asarray([r[k] for r in rows]) for k in rows[0]}


def retrieval_episodes(renv: RetrievalEnv, bank: Bank, estimates: np.ndarray, keys,
                       view: View, plan: Plan, localize: Localize | None = None,
                       vision_only: bool = False) -> dict:
    """One retrieval per scene of an evaluation bank from the given first estimates (N, 3);
    per-episode numpy arrays (`envs.retrieval.episode_metrics` plus the first estimate's
    error). With `vision_only`, the mechanical-search baseline instead (estimates unused,
    error NaN).

    Args:
      renv: the retrieval environment.
      bank: an evaluation `Bank` of N scenes.
      estimates: (N, 3) first localization estimates (m, world).
      keys: N PRNG keys, one per episode (`bank_episode_keys`).
      view: aim -> (cam_pos, cam_rot), the grasping view (`grasp_planner`).
      plan: the grasp planner callable (`grasp_planner`).
      localize: (key, task) -> (3,) estimate for re-localization rounds; None: never.
      vision_only: run `envs.retrieval.run_mechanical_search` instead.

    Returns:
      {name: (N,) array}: the `episode_metrics` keys, "scene" and "localization_error" (m).
    """
    rows = []
    for i in range(bank.num_scenes):
        task = bank.task(i)
        state = renv.reset(task, bank.item[i], int(bank.target[i]), estimates[i])
        if vision_only:
            state, _ = run_mechanical_search(renv, keys[i], state, view, plan)
        else:
            state, _ = run_retrieval(renv, keys[i], state, localize, view, plan)
        error = np.linalg.norm(np.asarray(estimates[i]) - np.asarray(task.tag))
        rows.append({**episode_metrics(state), "scene": i,
                     "localization_error": np.nan if vision_only else float(error)})
    return _stack(rows)


def first_scenes(bank: Bank, n: int | None) -> Bank:
    """The bank cut to its first `n` scenes (all when n is None or not fewer)."""
    import dataclasses
    if n is None or n >= bank.num_scenes:
        return bank
    return dataclasses.replace(bank, header={**bank.header, "count": n}, **{
        f.name: getattr(bank, f.name)[:n] for f in dataclasses.fields(bank)
        if f.name != "header"})


def injected_estimates(bank: Bank, error: float, seed: int) -> np.ndarray:
    """(N, 3) estimates exactly `error` from each scene's tag in a uniformly random direction
    (§8.3: errors added to the ground-truth location)."""
    rng = np.random.default_rng([seed, int(round(error * 1000))])
    d = rng.standard_normal((bank.num_scenes, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tags = bank.tag_pos[np.arange(bank.num_scenes), bank.target]
    return (tags + error * d).astype(np.float32)


# --- Figure and table numbers from per-episode data --------------------------------------------

def picks_summary(episodes: dict) -> dict:
    """{n, successes, success_rate, median_picks, p10_picks, p90_picks}: picks (grasps that
    lifted an item) over the successful episodes (§9.3 counts picks until the target is
    retrieved); picks are NaN when nothing succeeded."""
    ok = np.asarray(episodes["success"], bool)
    picks = np.asarray(episodes["picks"], float)[ok]
    pct = (lambda q: float(np.percentile(picks, q))) if ok.any() else (lambda q: float("nan"))
    return {"n": int(ok.size), "successes": int(ok.sum()), "success_rate": float(ok.mean()),
            "median_picks": pct(50), "p10_picks": pct(10), "p90_picks": pct(90)}


def efficiency_summary(episodes: dict) -> dict:
    """{n, mean_efficiency, ci95_low, ci95_high, success_rate}: mean retrieval efficiency
    (§8.3) with a normal 95% confidence interval, as Fig. 10 plots it."""
    e = np.asarray(episodes["efficiency"], float)
    half = 1.96 * e.std(ddof=1) / np.sqrt(e.size) if e.size > 1 else float("nan")
    return {"n": int(e.size), "mean_efficiency": float(e.mean()),
            "ci95_low": float(e.mean() - half), "ci95_high": float(e.mean() + half),
            "success_rate": float(np.mean(episodes["success"]))}


def by_category(per_bank: dict[str, dict], summarize: Callable[[dict], dict]) -> dict:
    """{category: summarize(episodes)} in the order of Fig. 7, the buried categories after the
    flat-cover ones (`envs.scenes.EVAL_CATEGORIES`; banks of a category joined)."""
    return {c: summarize(per_bank[c]) for c in EVAL_CATEGORIES if c in per_bank}


def _join(a: dict | None, b: dict) -> dict:
    return b if a is None else {k: np.concatenate([a[k], b[k]]) for k in b}


def _write_json(path: Path, data: dict) -> None:
    write_atomic(path, (json.dumps(data, indent=2, allow_nan=True) + "\n").encode())


def run_retrieval_eval(cfg: Config | None, policy_path, ggcnn_path, bank_paths, seed: int,
                       out_dir, progress: Callable[[str], None] | None = None,
                       planner: tuple[View, Plan] | None = None,
                       scenes: int | None = None) -> dict:
    """The whole retrieval evaluation; writes fig10/fig14/table2 .json/.png and
    `episodes.npz` under `out_dir` and returns the "retrieval" dict.

    The search runs in the policy's own config; `cfg` (default: that config) supplies the
    `grasp` and `retrieval` sections. Fig. 10 uses the LOS banks among `bank_paths`.
    `planner` (view, plan) replaces GG-CNN from `ggcnn_path` (a planner ablation, tests).

    Args:
      cfg: config whose grasp and retrieval sections replace the policy's; None: the policy's.
      policy_path: the search policy file (`agents.search.dqn.load_policy`).
      ggcnn_path: GG-CNN weights (`agents.grasping.ggcnn.load_ggcnn`), unused with `planner`.
      bank_paths: evaluation scene banks; bank b's episode i has key fold_in(fold_in(key(seed),
        b), i).
      seed: seed of the episode keys and of the injected errors (§8.3).
      out_dir: directory the files are written to (created).
      progress: called with one-line progress messages, or None.
      planner: (view, plan) to use instead of GG-CNN, or None.
      scenes: the first this many scenes of each bank; None: all.

    Returns:
      {"fig10", "fig14", "table2" (their JSON dicts), "files", "commit", "seed", "banks" (per
      bank its path, category, scenes, bank_seed and generator_version), "policy",
      "grasp_planner"}.
    """
    from agents.evaluation.figures import save_fig10, save_fig14, save_table2
    from agents.grasping.ggcnn import load_ggcnn
    from agents.grasping.planner import grasp_intrinsics
    from agents.search.dqn import greedy_policy, load_policy
    from envs.scenes import load_bank

    say = progress or (lambda msg: None)
    pcfg, qnet, qparams, _ = load_policy(policy_path)
    if cfg is not None:
        pcfg = with_sections(pcfg, cfg, GRASPING)
    planner_name = "given" if planner is not None else f"GG-CNN {ggcnn_path}"
    if planner is None:
        planner = grasp_planner(pcfg, *load_ggcnn(ggcnn_path, pcfg)[:2])
    view, plan = planner
    search = SearchEnv(pcfg)
    localize = policy_localizer(search, greedy_policy(qnet, qparams))
    renv = RetrievalEnv(pcfg, grasp_intrinsics(pcfg))
    ours, vision, injected = {}, {}, {e: None for e in FIG10_ERRORS}
    records = []
    for b, path in enumerate(bank_paths):
        bank = first_scenes(load_bank(path), scenes)
        records.append({"path": repo_relative(path), "category": bank.category,
                        "scenes": bank.num_scenes, "bank_seed": bank.header["seed"],
                        "generator_version": bank.header["generator_version"]})
        if bank.category not in EVAL_CATEGORIES:
            raise ValueError(f"{path}: retrieval needs an evaluation bank, got "
                             f"{bank.category!r}")
        n, c = bank.num_scenes, bank.category
        keys = list(bank_episode_keys(seed, b, n))
        say(f"{c}: localizing {n} scenes with the policy, retrieving, then vision-only "
            f"mechanical search")
        estimates = np.stack([localize(k, bank.task(i)) for i, k in enumerate(keys)])
        ours[c] = _join(ours.get(c), retrieval_episodes(renv, bank, estimates, keys, view,
                                                        plan, localize=localize))
        vision[c] = _join(vision.get(c), retrieval_episodes(renv, bank, estimates, keys, view,
                                                            plan, vision_only=True))
        if c.startswith("los"):
            for e in FIG10_ERRORS:
                say(f"{c}: retrieving from the tag plus {100 * e:.0f} cm of error")
                injected[e] = _join(injected[e], retrieval_episodes(
                    renv, bank, injected_estimates(bank, e, seed), keys, view, plan))
    fig14 = {"rfusion": by_category(ours, picks_summary),
             "vision_only": by_category(vision, picks_summary),
             "paper_median_picks": RETRIEVAL["fig14_median_picks"],
             "paper_vision_only_median_picks": RETRIEVAL["vision_only_median_picks"]}
    table2 = {"rfusion": by_category(ours, picks_summary),
              "paper_successes_of_10": RETRIEVAL["table2_successes_of_10"]}
    fig10 = {"rfusion": {f"{100 * e:.0f}": efficiency_summary(injected[e])
                         for e in FIG10_ERRORS if injected[e] is not None},
             "paper_mean_efficiency": RETRIEVAL["fig10_mean_efficiency"]}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, data, draw in (("fig10", fig10, save_fig10), ("fig14", fig14, save_fig14),
                             ("table2", table2, save_table2)):
        _write_json(out / f"{name}.json", data)
        files[name] = [str(out / f"{name}.json"), str(draw(out / f"{name}.png", data))]
    arrays = {f"{m}.{c}.{k}": v for m, per in (("rfusion", ours), ("vision_only", vision))
              for c, eps in per.items() for k, v in eps.items()}
    arrays.update({f"injected_{100 * e:.0f}cm.{k}": v for e, eps in injected.items()
                   if eps is not None for k, v in eps.items()})
    write_npz_atomic(out / "episodes.npz", arrays)
    return {"fig10": fig10, "fig14": fig14, "table2": table2, "files": files,
            "commit": git_commit(), "seed": seed,
            "banks": records, "policy": repo_relative(policy_path),
            "grasp_planner": planner_name}


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in np.asarray(v)) + ")"


def demo_retrieval(cfg: Config, qnet, qparams, ggcnn_path, bank: Bank, index: int,
                   key: jax.Array, gif_path, say: Callable[[str], None]) -> dict:
    """`rfusion demo`'s retrieval: localize (printing each vantage point: wrist, reading,
    candidates left, estimate), then grasp, verify, set aside, re-range and re-localize until
    the target is out (printing each step), on scene `index` of `bank`; writes an animated
    GIF of the episode to `gif_path`. Returns the episode's metrics and the GIF's path.

    Args:
      cfg: the whole config (the search, grasp and retrieval sections).
      qnet: the search Q-network (`agents.search.dqn.load_policy`).
      qparams: its parameters.
      ggcnn_path: GG-CNN weights (`agents.grasping.ggcnn.load_ggcnn`).
      bank: an evaluation `Bank`.
      index: the scene of `bank` to run.
      key: PRNG key, split between the localization and the retrieval.
      gif_path: where the GIF is written.
      say: called with each printed line.

    Returns:
      `envs.retrieval.episode_metrics` of the episode plus "gif": the GIF's path.
    """
    from agents.grasping.ggcnn import load_ggcnn
    from agents.grasping.planner import grasp_intrinsics
    from agents.search.dqn import greedy_policy
    from envs.scenes import LIBRARY
    from envs.search import antennas
    from envs.viewer import overview_depth, save_episode_gif
    from rfusion_jax.rf import round_trip_distance

    network, params, _ = load_ggcnn(ggcnn_path, cfg)
    trace_round = localization_tracer(SearchEnv(cfg), greedy_policy(qnet, qparams))
    task, target, items = bank.task(index), int(bank.target[index]), bank.item[index]
    tag = np.asarray(task.tag)
    name = lambda slot: LIBRARY[int(items[slot])].name
    frames = []
    k_loc, k_ret = jax.random.split(key)
    say(f"   target: the {name(target)} in slot {target}, tag at {_fmt(tag)} m, hidden under "
        f"{int(np.asarray(task.scene.active).sum()) - 1} other items")
    say("   vp  wrist (m)                  round trip  candidates  estimate (m)         error")
    state, trace = trace_round(k_loc, task)
    first = overview_depth(task.scene)
    for t, r in enumerate(trace):
        rt = f"{r['round_trip']:.3f} m" if r["valid"] else "no read"
        err = f"{100 * np.linalg.norm(r['estimate'] - tag):5.1f} cm" if r["estimate_ok"] else ""
        say(f"   {t + 1:2d}  {_fmt(r['wrist'])}  {rt:>10}  {r['candidates']:>10}  "
            f"{_fmt(r['estimate']) if r['estimate_ok'] else '':<21} {err}")
        frames.append({**first, "tag": tag, "wrists": np.stack([q["wrist"] for q in
                                                                 trace[:t + 1]]),
                       "estimate": r["estimate"] if r["estimate_ok"] else None,
                       "title": f"localize: vantage point {t + 1}, "
                                f"{r['candidates']} candidate voxels"})
    say(f"   -> localized after {len(trace)} vantage points; now grasp above the estimate")
    renv = RetrievalEnv(cfg, grasp_intrinsics(cfg))
    view, plan = grasp_planner(cfg, network, params)
    rstate = renv.reset(task, items, target, state.estimate, float(state.yaw))
    rstate, events = run_retrieval(renv, k_ret, rstate,
                                   lambda k, t: np.asarray(trace_round(k, t)[0].estimate),
                                   view, plan)
    scene_before = task.scene
    for e in events:
        if e["kind"] == "grasp":
            g = e["grasp"]
            what = "nothing" if e["held"] == NO_ITEM else f"the {name(e['held'])}"
            say(f"   grasp at {_fmt(g.centre)} m, yaw {np.degrees(float(g.yaw)):+.0f}°, "
                f"opening {100 * float(g.width):.1f} cm, quality {float(g.quality):.2f}: "
                f"lifts {what}")
            frames.append({**overview_depth(scene_before), "tag": tag,
                           "estimate": e["estimate"],
                           "grasp": (np.asarray(g.centre), float(g.yaw), float(g.width)),
                           "title": f"grasp {sum(f.get('grasp') is not None for f in frames) + 1}"
                                    f": lifts {what}"})
            scene_before = e["scene"]
            if e["held"] != NO_ITEM:
                wrist = renv.lifted_wrist(jax.tree.map(jnp.asarray, g))
                tx, rx, _ = antennas(cfg, wrist, jnp.asarray(g.yaw))
                fingertip = renv.lifted_fingertips(jax.tree.map(jnp.asarray, g))
                r = e["reading"]
                rt = f"{float(r.round_trip):.3f} m" if bool(r.valid) else "no read"
                beside = " (then ranged from beside the pile)" if "absent_reading" in e else ""
                verdict = "the target: done" if e["verified"] else "not the target: set aside"
                say(f"   verify: round trip {rt} against "
                    f"{float(round_trip_distance(fingertip, tx, rx)):.3f} m to the "
                    f"fingertips{beside} -> {verdict}")
        elif e["kind"] == "rerange":
            r = e["reading"]
            rt = f"{float(r.round_trip):.3f} m" if bool(r.valid) else "no read"
            say(f"   re-range above the estimate: {rt} -> "
                f"{'the target moved: localize again' if e['moved'] else 'still there'}")
        else:
            say(f"   re-localized: estimate {_fmt(e['estimate'])} m, error "
                f"{100 * np.linalg.norm(e['estimate'] - np.asarray(rstate.task.tag)):.1f} cm")
    m = episode_metrics(rstate)
    frames.append({**overview_depth(rstate.task.scene), "estimate": rstate.estimate,
                   "title": ("retrieved the target" if m["success"] else "failed") +
                            f" after {m['picks']} picks"})
    return {**m, "gif": save_episode_gif(gif_path, frames)}
