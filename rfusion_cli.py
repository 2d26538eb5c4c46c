"""The `rfusion` command line: the one entry point above every package.

    rfusion demo   [--policy PATH] [--ggcnn PATH] [--set KEY=VALUE ...] [--episodes N]
                   [--scene N] [--targets N] [--seed S] [--out DIR]
    rfusion config [--config PATH] [--set KEY=VALUE ...]
    rfusion train  [--config PATH] [--set KEY=VALUE ...] (--out RUN_DIR | --resume RUN_DIR)
    rfusion sweep  [--config PATH] [--set KEY=VALUE ...] [--grid KEY=V1,V2,... ...] [--seeds N]
                   [--eval-episodes N] --out SWEEP_DIR [--resume]
    rfusion train-grasp [--config PATH] [--set KEY=VALUE ...] (--out RUN_DIR | --resume RUN_DIR)
    rfusion eval   [--policy PATH] [--no-vision-policy PATH] [--bank PATH ...]
                   [--methods rfusion,array,no_rl_vision,rl_no_vision,no_rotation,random]
                   [--orientation-scenes N] [--retrieval [--targets N] [--retrieval-scenes N]]
                   [--compare-model gaussian|channel [--compare-policy PATH]] [--seed S] --out DIR
    rfusion scenes --category CATEGORY|train --count N --seed S --out PATH.npz [--backend B]
    rfusion run    --robot sim|ur5e [--config PATH] [--set hardware.host=ADDRESS] [--dry-run]
    rfusion replay SESSION [--set KEY=VALUE ...]
    rfusion calibrate --poses POSES.json --out WRIST.yaml

Errors print one line; `--debug` shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rfusion_jax.files import REPO_ROOT

DEFAULT_CONFIG = REPO_ROOT / "configs" / "default.yaml"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, action="append", default=None,
                   help="YAML config file; repeatable: later files override earlier ones key "
                        f"by key (default: {DEFAULT_CONFIG})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set train.num_envs=4096 (repeatable)")


def _load(args):
    from rfusion_jax.config import load_config
    return load_config(args.config or [DEFAULT_CONFIG], args.overrides)


def cmd_config(args) -> int:
    import yaml

    from rfusion_jax.config import config_hash, to_dict
    cfg = _load(args)
    print(yaml.safe_dump(to_dict(cfg), sort_keys=False).rstrip())
    print(f"# config hash: {config_hash(cfg)}")
    return 0


def cmd_demo(args) -> int:
    import jax
    import numpy as np

    from agents.evaluation.ordered import demo_ordered, parse_targets
    from agents.evaluation.retrieval import GRASPING, demo_retrieval
    from agents.search.baselines import array_scan
    from agents.search.dqn import greedy_policy, load_policy
    from agents.search.rollout import greedy_episode
    from envs.scenes import CATEGORIES, load_bank
    from envs.search import SearchEnv
    from envs.viewer import save_search_figure
    from rfusion_jax.config import load_config, with_sections

    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    n_items = parse_targets(args.targets)
    cfg, network, params, header = load_policy(args.policy)
    cfg = with_sections(cfg, load_config(DEFAULT_CONFIG), GRASPING, args.overrides)
    env = SearchEnv(cfg)
    policy = greedy_policy(network, params)
    methods = {"rfusion": jax.jit(jax.vmap(greedy_episode(env, policy))),
               "array scan": jax.jit(jax.vmap(lambda k, t: array_scan(env, k, t)))}
    info = jax.jit(jax.vmap(env.info))
    print(f"1. Search with the shipped policy ({args.policy}, iteration "
          f"{header.get('iteration')}) and the 9-point array scan (§9.2) on the first "
          f"{args.episodes} built-in scenes of each category (compiling ...)", flush=True)
    print(f"   {'category':<20} {'method':<11} {'median error':>12} {'median travel':>14} "
          f"{'vantage points':>15}")
    totals = {m: {"error": [], "travelled": []} for m in methods}
    drawn = {}  # the first NLOS one-pile episode of each method, for the figure
    for c, category in enumerate(CATEGORIES):
        bank = load_bank(REPO_ROOT / "data" / f"eval_{category}.npz", expect_category=category)
        scenes, targets = bank.episodes()
        n = min(args.episodes, len(scenes))
        tasks = bank.tasks(scenes[:n], targets[:n])
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), c), n)
        for name, run in methods.items():
            states = run(keys, tasks)
            if category == "nlos_one_pile":
                drawn[name] = jax.tree.map(lambda x: x[0], states)
            r = jax.tree.map(np.asarray, info(states))
            totals[name]["error"] += list(r["error"])
            totals[name]["travelled"] += list(r["travelled"])
            print(f"   {category:<20} {name:<11} {100 * np.median(r['error']):>10.1f} cm "
                  f"{np.median(r['travelled']):>12.2f} m {np.median(r['vantage_points']):>15.0f}")
    ours, scan = (np.median(totals[m]["travelled"]) for m in methods)
    print(f"   all: rfusion travels {ours:.2f} m against the scan's {scan:.2f} m "
          f"({scan / ours:.1f}x less), median error "
          f"{100 * np.median(totals['rfusion']['error']):.1f} cm against "
          f"{100 * np.median(totals['array scan']['error']):.1f} cm")

    figure = save_search_figure(
        Path(args.out) / "fusion.png", env, list(drawn.items()),
        "Dense RF-visual geometric fusion (RFusion §3) in the first NLOS one-pile episode: the "
        "views carve away the space they see free, the table bounds the rest, and each range "
        "reading cuts a shell\nthrough that dense cloud (Eq. 2); the policy (top) buys the "
        "aperture it needs in fewer moves than the 9-point array scan (bottom).")
    print(f"2. The fusion of both searches in the first NLOS one-pile episode: {figure}")

    bank = load_bank(REPO_ROOT / "data" / "eval_nlos_two_piles.npz",
                     expect_category="nlos_two_piles")
    if n_items > 1:
        print(f"3. Retrieve {n_items} items in order (§2) from NLOS two-pile scene {args.scene}, "
              f"re-using the carved cloud and the valid readings between them, with the policy "
              f"and GG-CNN ({args.ggcnn}) (compiling ...)", flush=True)
        items = demo_ordered(cfg, network, params, args.ggcnn, bank, args.scene, n_items,
                             jax.random.PRNGKey(args.seed), lambda line: print(line, flush=True))
        print(f"   retrieved {sum(r['success'] for r in items)} of {n_items} items in "
              f"{sum(r['picks'] for r in items)} picks")
        return 0
    print(f"3. Localize, declutter and retrieve (§5) on NLOS two-pile scene {args.scene}, with "
          f"the policy and GG-CNN ({args.ggcnn}) (compiling ...)", flush=True)
    result = demo_retrieval(cfg, network, params, args.ggcnn, bank, args.scene,
                            jax.random.PRNGKey(args.seed), Path(args.out) / "retrieval.gif",
                            lambda line: print(line, flush=True))
    print(f"   {'retrieved' if result['success'] else 'did not retrieve'} the target after "
          f"{result['picks']} picks (retrieval efficiency {result['efficiency']:.2f}, §8.3); "
          f"animation: {result['gif']}")
    return 0


def cmd_scenes(args) -> int:
    from envs.scenes import generate_bank, load_bank, save_bank
    cfg = _load(args)
    if args.count < 1:
        raise ValueError(f"--count must be at least 1, got {args.count}")
    t0 = time.perf_counter()

    def progress(msg):
        print(f"  [{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    print(f"Generating {args.count} '{args.category}' scenes (seed {args.seed}, backend "
          f"{args.backend}) ...", flush=True)
    bank = generate_bank(args.category, args.count, args.seed, cfg, backend=args.backend,
                         settle_steps=args.settle_steps, progress=progress)
    path = save_bank(bank, args.out)
    load_bank(path, expect_category=args.category)  # what was written reads back
    drops = int(bank.attempts.sum()) + bank.num_scenes
    print(f"{bank.num_scenes} scenes, {drops} drops settled, "
          f"{bank.active.sum(1).mean():.1f} active objects per scene, "
          f"{time.perf_counter() - t0:.0f} s ({bank.header['backend']}); "
          f"config hash {bank.header['config_hash']}")
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


def cmd_train(args) -> int:
    import os

    import jax
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from agents.search.trainer import run_training
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):  # multi-host: one process per host
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU hosts; GPUs: NCCL
        jax.distributed.initialize()
    cfg = _load(args)
    out = args.resume or args.out
    if out is None:
        raise ValueError("give --out RUN_DIR for a new run, or --resume RUN_DIR")
    columns = [TextColumn("[bold]train"), BarColumn(), TextColumn("{task.completed:.0f}/"
               "{task.total:.0f} it"), TextColumn("{task.fields[rate]}"),
               TextColumn("{task.fields[stats]}"), TimeRemainingColumn()]
    with Progress(*columns) as bar:
        task = bar.add_task("train", total=cfg.train.iterations, rate="", stats="")
        clock = {"t": time.perf_counter(), "steps": 0.0}

        def on_progress(m):
            now, steps = time.perf_counter(), float(m["env_steps"])
            rate = (steps - clock["steps"]) / max(now - clock["t"], 1e-9)
            clock.update(t=now, steps=steps)
            bar.update(task, completed=float(m["iteration"]), rate=f"{rate:,.0f} env-steps/s",
                       stats=f"ε {float(m['epsilon']):.2f}")

        def on_chunk(r):
            bar.update(task, completed=r["iteration"],
                       stats=f"return {r['mean_return']:.2f}, eval error "
                             f"{100 * r['eval_median_error_m']:.1f} cm, travel "
                             f"{r['eval_median_travel_m']:.2f} m")
        result = run_training(cfg, out, resume=args.resume is not None,
                              on_progress=on_progress, on_chunk=on_chunk,
                              init_policy=args.init_policy)
    print(f"evaluation ({cfg.train.eval_bank}, {result.get('n', 0)} episodes): median error "
          f"{100 * result.get('median_error_m', float('nan')):.2f} cm, median travel "
          f"{result.get('median_travel_m', float('nan')):.2f} m, success "
          f"{100 * result.get('success_rate', float('nan')):.0f}%")
    print(f"policy: {Path(out) / 'policy.msgpack'}")
    return 0


def cmd_sweep(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from agents.search.sweep import run_sweep
    cfg = _load(args)
    columns = [TextColumn("[bold]{task.description}"), BarColumn(),
               TextColumn("{task.completed:.0f}/{task.total:.0f} {task.fields[unit]}"),
               TextColumn("{task.fields[note]}"), TimeElapsedColumn()]
    with Progress(*columns) as bar:
        runs = bar.add_task("sweep", total=0, unit="runs", note="")
        its = bar.add_task("group", total=0, unit="it", note="")

        def progress(e):
            bar.update(runs, total=e["runs_total"], completed=e["runs_done"],
                       note=f"group {e['group']}/{e['groups']}: {e['label']}")
            rate = f"{e['env_steps_per_s']:,.0f} env-steps/s" if "env_steps_per_s" in e else ""
            bar.update(its, total=e["iterations"], completed=e["iteration"],
                       description=f"{e['runs']} runs", note=rate or e["phase"])
        doc = run_sweep(cfg, args.grid, args.seeds, args.out, resume=args.resume,
                        eval_episodes=args.eval_episodes, progress=progress)
    top = doc["best"]
    print(f"{sum(len(g['runs']) for g in doc['groups'].values())} runs in "
          f"{len(doc['groups'])} compiled groups; best: {top['label']} "
          f"({top['seeds_meeting_bar']}/{top['seeds']} seeds meet the issue-5 bar, median "
          f"error {100 * top['median_error_m']['median']:.2f} cm, median travel "
          f"{top['median_travel_m']['median']:.2f} m, success "
          f"{100 * top['success_rate']['median']:.0f}%)")
    print(f"results: {Path(args.out) / 'sweep.json'}, {Path(args.out) / 'sweep.csv'}, "
          f"{Path(args.out) / 'curves.png'}; best config: {Path(args.out) / 'best.yaml'}")
    return 0


def cmd_train_grasp(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from agents.grasping.train import WEIGHTS, run_grasp_training
    cfg = _load(args)
    out = args.resume or args.out
    if out is None:
        raise ValueError("give --out RUN_DIR for a new run, or --resume RUN_DIR")
    columns = [TextColumn("[bold]train-grasp"), BarColumn(), TextColumn("{task.description}"),
               TextColumn("{task.fields[stats]}"), TimeRemainingColumn()]
    t0 = time.perf_counter()
    with Progress(*columns) as bar:
        task = bar.add_task("", total=cfg.grasp_train.steps, stats="")

        def on_progress(r):
            stats = f"{r['steps_per_second']:.1f} steps/s, loss {r['loss']:.4f}"
            if "val_best_correct" in r:
                stats += (f", val correct {100 * r['val_best_correct']:.0f}% (in mask "
                          f"{100 * r['val_in_mask_correct']:.0f}%)")
            bar.update(task, completed=r["step"], description=f"step {r['step']}", stats=stats)

        result = run_grasp_training(cfg, out, resume=args.resume is not None,
                                    on_progress=on_progress,
                                    on_status=lambda m: bar.update(task, description=m))
    print(f"validation ({result.get('val_crops', 0)} crops with a grasp): best grasp correct "
          f"{100 * result.get('val_best_correct', float('nan')):.1f}%, inside the attention "
          f"mask {100 * result.get('val_in_mask_correct', float('nan')):.1f}% (IoU > 0.25, "
          f"angle within 30°); {time.perf_counter() - t0:.0f} s")
    print(f"weights: {Path(out) / WEIGHTS}")
    return 0


def cmd_eval(args) -> int:
    import json

    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from agents.evaluation.evaluate import run_eval
    from agents.evaluation.ordered import parse_targets
    banks = args.bank or sorted((REPO_ROOT / "data").glob("eval_*.npz"))
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    targets = parse_targets(args.targets)
    if args.retrieval_scenes is not None and args.retrieval_scenes < 1:
        raise ValueError(f"--retrieval-scenes must be at least 1, got {args.retrieval_scenes}")
    if args.retrieval and targets > 1:  # every list drawn before anything is computed
        from agents.evaluation.ordered import target_lists
        target_lists(banks, targets, args.seed, args.retrieval_scenes)
    with Progress(SpinnerColumn(), TextColumn("[bold]eval"), TextColumn("{task.description}"),
                  TimeElapsedColumn()) as bar:
        task = bar.add_task("loading")
        result = run_eval(args.policy, banks, methods, args.seed, args.out,
                          tuple(args.overrides), no_vision_policy=args.no_vision_policy,
                          orientation_scenes=args.orientation_scenes, episodes=args.episodes,
                          progress=lambda msg: bar.update(task, description=msg),
                          compare_model=args.compare_model, compare_policy=args.compare_policy)
        if args.retrieval and targets > 1:
            from agents.evaluation.ordered import add_ordered, run_ordered_eval
            from rfusion_jax.config import load_config
            ordered = run_ordered_eval(
                load_config(DEFAULT_CONFIG, args.overrides), args.policy, args.ggcnn, banks,
                targets, args.seed, Path(args.out) / "retrieval",
                progress=lambda msg: bar.update(task, description=msg),
                scenes=args.retrieval_scenes)
            add_ordered(args.out, ordered)
        elif args.retrieval:
            from agents.evaluation.report import add_retrieval
            from agents.evaluation.retrieval import run_retrieval_eval
            from rfusion_jax.config import load_config
            retrieval = run_retrieval_eval(
                load_config(DEFAULT_CONFIG, args.overrides), args.policy, args.ggcnn, banks,
                args.seed, Path(args.out) / "retrieval",
                progress=lambda msg: bar.update(task, description=msg),
                scenes=args.retrieval_scenes)
            add_retrieval(args.out, retrieval)
            result["retrieval"] = json.loads((Path(args.out) / "summary.json").read_text())[
                "retrieval"]
    def rate(r):
        f = r.get("reread_fraction")
        return "–" if f is None else f"{100 * f:.1f}%"
    print(f"{'method':<13} {'n':>5} {'median err':>11} {'p90 err':>8} {'median travel':>14} "
          f"{'vantage':>8} {'success':>8} {'re-reads':>9}")
    runs = [(result.get("rf_model", ""), result)]
    if result.get("compare"):
        runs.append((result["compare"]["model"], json.loads(
            (Path(args.out) / result["compare"]["dir"] / "summary.json").read_text())))
    for model, res in runs:
        if len(runs) > 1:
            print(f"rf.model = {model}")
        for name, r in res["methods"].items():
            print(f"{name:<13} {r['n']:>5} {100 * r['median_error_m']:>9.2f}cm "
                  f"{100 * r['p90_error_m']:>6.1f}cm {r['median_travel_m']:>12.2f} m "
                  f"{r['median_vantage_points']:>8.0f} {100 * r['success_rate']:>7.0f}% "
                  f"{rate(r):>9}")
    print("banks: " + ", ".join(f"{b['path']} ({b['category']}, {b['scenes']} scenes, bank "
                                f"seed {b['seed']}, generator v{b['generator_version']})"
                                for b in result["bank"]) + f"; seed {args.seed}")

    def picks(r):
        return ("no success" if r["median_picks"] is None else
                f"median picks {r['median_picks']:.1f}, p90 {r['p90_picks']:.1f}")
    for cat, r in result.get("retrieval", {}).items():
        v = r["vision_only"]
        print(f"retrieval {cat:<20} n {r['n']:>3}  success {100 * r['success_rate']:>4.0f}%  "
              f"{picks(r)}  | vision-only: success {100 * v['success_rate']:.0f}%, {picks(v)}")
    if args.retrieval and targets > 1:
        from agents.evaluation.ordered import ordered_lines
        print("\n".join(ordered_lines(ordered)))
    print(f"summary: {Path(args.out) / 'summary.json'}; report: {Path(args.out) / 'report.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rfusion", description="RF-visual search and retrieval "
                                 "of RFID-tagged objects (RFusion, SenSys 2021) in JAX.")
    ap.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = ap.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the fusion figure, the shipped policy searching the "
                          "built-in scenes beside the array scan, then one NLOS retrieval")
    demo.add_argument("--policy", type=Path, default=REPO_ROOT / "checkpoints" / "policy.msgpack",
                      help="policy file (default: the shipped one)")
    demo.add_argument("--set", dest="overrides", action="append", default=[],
                      metavar="KEY=VALUE", help="override a value of the policy's config (its "
                      "grasp and retrieval sections are configs/default.yaml's)")
    demo.add_argument("--episodes", type=int, default=4,
                      help="scenes per category (default: %(default)s)")
    demo.add_argument("--ggcnn", type=Path, default=REPO_ROOT / "checkpoints" / "ggcnn.msgpack",
                      help="GG-CNN weights (default: the shipped ones)")
    demo.add_argument("--scene", type=int, default=13,
                      help="NLOS two-pile scene retrieved in step 3 (default: %(default)s)")
    demo.add_argument("--targets", default="1", metavar="N",
                      help="step 3 retrieves N items of the scene in order, re-using the carved "
                           "cloud and valid readings between them (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"),
                      help="where the figure goes (default: %(default)s)")
    demo.set_defaults(func=cmd_demo)

    from envs.scenes import EVAL_CATEGORIES, TRAIN
    scenes = sub.add_parser("scenes", help="generate a bank of settled scenes (.npz)")
    _add_config_args(scenes)
    scenes.add_argument("--category", required=True, choices=[TRAIN, *EVAL_CATEGORIES],
                        help="'train' (§6.2), an evaluation category of Fig. 7 (NLOS targets "
                             "under flat covers) or an NLOS one with '_buried' (the target "
                             "buried by the drop itself, generator version 2)")
    scenes.add_argument("--count", type=int, required=True, help="number of scenes")
    scenes.add_argument("--seed", type=int, default=0, help="bank seed (default: %(default)s)")
    scenes.add_argument("--out", type=Path, required=True, help="output .npz path")
    scenes.add_argument("--backend", default="auto", choices=["auto", "rollout", "mjx"],
                        help="settling physics: MuJoCo C rollout (CPU default) or MJX "
                             "(accelerator default) (default: %(default)s)")
    scenes.add_argument("--settle-steps", type=int, default=None,
                        help="physics steps per drop (default: scenes.settle_steps)")
    scenes.set_defaults(func=cmd_scenes)

    train = sub.add_parser("train", help="train the DQN policy (checkpoints, logs, policy)")
    _add_config_args(train)
    train.add_argument("--out", type=Path, help="new run directory")
    train.add_argument("--resume", type=Path, metavar="RUN_DIR",
                       help="continue the run in RUN_DIR from its last checkpoint")
    train.add_argument("--init-policy", type=Path, metavar="POLICY",
                       help="start from this policy's network (a second training stage)")
    train.set_defaults(func=cmd_train)

    sweep = sub.add_parser("sweep", help="train seeds x a grid of settings (traced ones in one "
                           "compile) and check each run against the issue-5 bar")
    _add_config_args(sweep)
    sweep.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="values of one config key to sweep (repeatable; every combination "
                            "runs), e.g. --grid train.learning_rate=1e-4,3e-4,1e-3")
    sweep.add_argument("--seeds", type=int, default=1, metavar="N",
                       help="seeds per combination: train.seed + 0 .. N-1 (default: %(default)s)")
    sweep.add_argument("--eval-episodes", type=int, default=None, metavar="N",
                       help="evaluate each run on the first N episodes of each evaluation bank "
                            "(default: all)")
    sweep.add_argument("--out", type=Path, required=True, metavar="SWEEP_DIR",
                       help="sweep directory")
    sweep.add_argument("--resume", action="store_true",
                       help="continue the sweep in --out, skipping the groups it finished")
    sweep.set_defaults(func=cmd_sweep)

    grasp = sub.add_parser("train-grasp", help="train GG-CNN on simulated grasp crops "
                           "(checkpoints, logs, weights)")
    _add_config_args(grasp)
    grasp.add_argument("--out", type=Path, help="new run directory")
    grasp.add_argument("--resume", type=Path, metavar="RUN_DIR",
                       help="continue the run in RUN_DIR from its last checkpoint")
    grasp.set_defaults(func=cmd_train_grasp)

    ev = sub.add_parser("eval", help="evaluate the policy and baselines on scene banks")
    ev.add_argument("--policy", type=Path, default=REPO_ROOT / "checkpoints" / "policy.msgpack",
                    help="policy file (default: the shipped one)")
    ev.add_argument("--bank", type=Path, action="append",
                    help="scene bank (repeatable; default: every data/eval_*.npz)")
    ev.add_argument("--no-vision-policy", type=Path,
                    default=REPO_ROOT / "checkpoints" / "policy_rl_no_vision.msgpack",
                    help="the RF-only policy of method rl_no_vision (default: the shipped one)")
    ev.add_argument("--methods", default="rfusion,array,no_rl_vision,rl_no_vision,no_rotation,"
                    "random", help="comma-separated methods (default: %(default)s)")
    ev.add_argument("--retrieval", action="store_true",
                    help="also run the retrieval evaluation (Fig. 10, Fig. 14, Table 2, the "
                         "vision-only baseline) into OUT/retrieval and the report")
    ev.add_argument("--ggcnn", type=Path, default=REPO_ROOT / "checkpoints" / "ggcnn.msgpack",
                    help="GG-CNN weights for --retrieval (default: the shipped ones)")
    ev.add_argument("--targets", default="1", metavar="N",
                    help="with --retrieval: retrieve N items of each scene in order (the "
                         "designated target, then N-1 others drawn with the seed), re-using "
                         "and from scratch, instead of Fig. 10, 14 and Table 2 (default: "
                         "%(default)s)")
    ev.add_argument("--retrieval-scenes", type=int, default=None, metavar="N",
                    help="with --retrieval: the first N scenes of each bank (default: all)")
    ev.add_argument("--orientation-scenes", type=int, default=20,
                    help="scenes per bank for Table 1, at each of 6 tag orientations "
                         "(0: skip; default: %(default)s)")
    ev.add_argument("--episodes", type=int, default=None,
                    help="evaluate this many episodes of each bank, drawn with the seed "
                         "(default: all), e.g. 500 of data/train.npz to choose a stopping "
                         "rule away from the evaluation banks")
    ev.add_argument("--compare-model", choices=("gaussian", "channel"), default=None,
                    help="evaluate the same episodes, keys and methods again with rf.model "
                         "switched to this one, into OUT/MODEL, and set both models side by "
                         "side in OUT/report.md (issue 17; default: one model)")
    ev.add_argument("--compare-policy", type=Path, default=None,
                    help="with --compare-model: the policy trained on that model (default: "
                         "--policy again)")
    ev.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    ev.add_argument("--out", type=Path, required=True, help="output directory")
    ev.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a value of the policy's config, e.g. --set "
                         "localize.stop_tol=0.03 (repeatable)")
    ev.set_defaults(func=cmd_eval)

    config = sub.add_parser("config", help="print the resolved config and its hash")
    _add_config_args(config)
    config.set_defaults(func=cmd_config)

    from hardware.cli import add_commands  # run, replay, calibrate (hardware/cli.py)
    add_commands(sub, REPO_ROOT)
    return ap


def error_line(command: str, e: BaseException) -> str:
    """The one line a failed command prints: its name, and the error's message on one line
    (the error's type where the message is empty)."""
    from rfusion_jax.files import one_line
    message = one_line(e, limit=2000) or type(e).__name__
    return f"rfusion {command}: error: {message}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"rfusion {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # one line for users; the traceback behind --debug
        if args.debug:
            raise
        print(error_line(args.command, e), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
