"""The evaluation: every method on one bank, paired trials, post-hoc stopping rules, the
figures' JSON and `report.md` recomputed from the files, and refusal of mismatched inputs."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import CheckpointError, save
from agents.evaluation.evaluate import METHODS, run_eval, stop_index
from agents.evaluation.paper import RETRIEVAL, STOPPING_CRITERIA
from agents.evaluation.report import bootstrap_ci, render_report
from agents.search.baselines import SQUARE_SIDE, square_points
from agents.search.dqn import QNetwork, save_policy
from agents.search.rollout import sample_episodes
from envs.scenes import BankError, load_bank
from envs.search import OBS_SIZE, SearchEnv
from rfusion_jax.config import load_config

ROOT = Path(__file__).resolve().parents[1]
BANK = ROOT / "data/eval_los_scattered.npz"
SMOKE = ["env.max_vantage_points=10", "train.hidden=[32, 32]"]
NO_VISION = SMOKE + ["env.use_vision=false", "env.start_points=3"]


def _policy(path, overrides, seed=0):
    cfg = load_config(ROOT / "configs/smoke.yaml", overrides)
    net = QNetwork(75, (32, 32))
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros((1, OBS_SIZE)))
    return save_policy(path, net, params, cfg, 0)


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    policy, nv = _policy(d / "p.msgpack", SMOKE), _policy(d / "nv.msgpack", NO_VISION, 1)
    result = run_eval(policy, [BANK], list(METHODS), 3, d / "out", no_vision_policy=nv,
                      orientation_scenes=8)
    return d / "out", result, dict(np.load(d / "out" / "episodes.npz"))


@pytest.mark.slow
def test_every_method_runs_and_the_summary_matches_the_episodes(evaluation):
    out, result, ep = evaluation
    n = load_bank(BANK).num_scenes
    assert list(result["methods"]) == list(METHODS)
    for m, r in result["methods"].items():
        assert r["n"] == n
        assert r["median_error_m"] == pytest.approx(np.median(ep[f"{m}.error"]))
        assert r["p90_travel_m"] == pytest.approx(np.percentile(ep[f"{m}.travelled"], 90))
        assert np.all(np.isfinite(ep[f"{m}.error"]))
    assert result["bank"][0]["generator_version"] == load_bank(BANK).header["generator_version"]
    assert np.all(ep["array.vantage_points"] == 10)
    assert np.all(ep["no_rl_vision.vantage_points"] == 5)  # §9.2b: stop after the fifth
    assert np.all(ep["rl_no_vision.vantage_points"] >= 3)


@pytest.mark.slow
def test_paired_trials_share_scenes_starts_and_noise(evaluation):
    _, _, ep = evaluation
    for m in METHODS:  # the same random start pose for every method, a different one per trial
        np.testing.assert_array_equal(ep[f"{m}.start_wrist"], ep["rfusion.start_wrist"])
    assert len(np.unique(ep["rfusion.start_wrist"][:, 0])) == len(ep["rfusion.start_wrist"])
    for m in ("array", "no_rl_vision", "random"):  # the same first reading: the same noise
        np.testing.assert_array_equal(ep[f"{m}.first_round_trip"],
                                      ep["rfusion.first_round_trip"])


@pytest.mark.slow
def test_post_hoc_stopping_reproduces_the_environments_own_rule(evaluation):
    out, result, ep = evaluation
    cfg = load_config(ROOT / "configs/smoke.yaml", SMOKE)
    rule = (cfg.localize.stop_tol, cfg.localize.stop_consecutive)
    assert rule in STOPPING_CRITERIA
    i = jax.vmap(lambda e, f: stop_index(e, f, *rule))(ep["rfusion_steps.estimate"],
                                                       ep["rfusion_steps.fresh"])
    rows = np.arange(len(i))
    same = np.isclose(ep["rfusion_steps.error"][rows, np.asarray(i)], ep["rfusion.error"],
                      atol=1e-5)
    assert np.mean(same) >= 0.95  # stop decisions equal, bar float differences between graphs
    fig9 = json.loads((out / "fig9.json").read_text())
    row = next(r for r in fig9["criteria"] if (r["tol_m"], r["consecutive"]) == rule)
    assert row["travel_m"]["median"] == pytest.approx(
        result["methods"]["rfusion"]["median_travel_m"], rel=0.05)


def _rendered_from_the_json_alone(out: Path, tmp: Path) -> str:
    """`render_report` in a copy of the run's directory without its per-episode arrays (the
    JSON files and the figures it links)."""
    alone = tmp / "json_only"
    alone.mkdir()
    for f in out.iterdir():
        if f.is_file() and f.suffix != ".npz":
            (alone / f.name).write_bytes(f.read_bytes())
    assert not list(alone.glob("*.npz"))
    return render_report(alone)


@pytest.mark.slow
def test_report_is_recomputed_from_the_json_files(evaluation, tmp_path):
    out, result, ep = evaluation
    assert (out / "report.md").read_text() == _rendered_from_the_json_alone(out, tmp_path)
    rows = {r["quantity"]: r for r in json.loads((out / "report.json").read_text())["rows"]}
    med = np.median
    assert rows["RFusion median travel"]["ours"] == pytest.approx(med(ep["rfusion.travelled"]))
    assert rows["travel ratio, array / RFusion (medians)"]["ours"] == pytest.approx(
        med(ep["array.travelled"]) / med(ep["rfusion.travelled"]))
    assert rows["RFusion (No RL, Vision) p90 error"]["ours"] == pytest.approx(
        np.percentile(ep["no_rl_vision.error"], 90))
    for r in rows.values():
        lo, hi = r["ci95"]
        assert lo <= r["ours"] + 1e-12 and r["ours"] <= hi + 1e-12, r["quantity"]
    fig8 = json.loads((out / "fig8.json").read_text())
    col = fig8["vantage_points"].index(3)
    assert fig8["median_error_m"][col] == pytest.approx(med(ep["rfusion_steps.error"][:, 2]))
    for name in ("fig8", "fig9", "fig11", "fig12", "fig13", "table1"):
        assert (out / f"{name}.json").exists() and (out / f"{name}.png").stat().st_size > 1000
        assert f"{name}.png" in (out / "report.md").read_text()


@pytest.mark.slow
def test_without_rotation_a_crossed_tag_is_never_read(evaluation):
    out, _, _ = evaluation
    t1 = json.loads((out / "table1.json").read_text())
    at = t1["orientations_deg"].index(90)
    fails = {m: r["failed_rate"] for m, r in t1["methods"].items()}
    assert fails["no_rotation"][at] >= 0.5 and fails["rfusion"][at] == 0.0  # §9.4: "Failed"
    assert fails["no_rotation"][0] < fails["no_rotation"][at]
    for r in t1["methods"].values():  # a median only where most episodes localize
        assert all((e is None) == (f > 0.5) for e, f in zip(r["median_error_m"],
                                                             r["failed_rate"]))


@pytest.mark.slow
def test_square_points_are_the_papers_square_around_the_candidates():
    cfg = load_config(ROOT / "configs/smoke.yaml", SMOKE)
    env = SearchEnv(cfg)
    bank = load_bank(BANK)
    for i in range(2):
        state, _ = jax.jit(env.reset)(jax.random.PRNGKey(i), bank.task(i))
        pts = np.asarray(square_points(env, state))
        centre = np.asarray(env.candidate_region(env.candidates(state))[0])
        np.testing.assert_allclose(pts[:, :2].mean(0), centre[:2], atol=1e-6)
        sides = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]])[:, :2], axis=0), axis=1)
        np.testing.assert_allclose(sides, SQUARE_SIDE, atol=1e-6)  # a tour of the square
        np.testing.assert_allclose(pts[:, 2], float(state.wrist[2]))
        d = np.linalg.norm(pts[:, :2] - np.asarray(state.wrist[:2]), axis=1)
        assert np.argmin(d) == 0


def _stop_reference(est, fresh, tol, k):
    for t in range(len(est)):
        if t + 1 >= k and all(fresh[t - k + 1:t + 1]) and all(
                np.linalg.norm(est[j] - est[j - 1]) < tol for j in range(t - k + 2, t + 1)):
            return t
    return len(est) - 1


@pytest.mark.parametrize("seed", range(12))
def test_stop_index_matches_a_python_loop(seed):
    rng = np.random.default_rng(seed)
    est = np.cumsum(rng.normal(0, 0.03, (10, 3)), axis=0).astype(np.float32)
    fresh = rng.random(10) > 0.2
    for tol, k in STOPPING_CRITERIA:
        got = int(stop_index(jnp.asarray(est), jnp.asarray(fresh), tol, k))
        assert got == _stop_reference(est, fresh, tol, k), (tol, k)


@pytest.mark.parametrize("seed", range(3))
def test_bootstrap_interval_agrees_with_scipy(seed):
    from scipy.stats import bootstrap
    x = np.random.default_rng(seed).lognormal(0, 0.5, 400)
    ours = bootstrap_ci(np.median, x, seed=seed)
    ref = bootstrap((x,), np.median, method="percentile", n_resamples=4000,
                    random_state=seed).confidence_interval
    width = ref.high - ref.low
    assert abs(ours[0] - ref.low) < 0.25 * width and abs(ours[1] - ref.high) < 0.25 * width


def test_sample_episodes_draws_distinct_episodes_in_bank_order():
    bank = load_bank(BANK)
    tasks = bank.tasks(*bank.episodes())
    n = len(tasks.tag)
    few = sample_episodes(tasks, 7, seed=3)
    rows = [int(np.flatnonzero(np.all(np.asarray(tasks.tag) == t, axis=1))[0])
            for t in np.asarray(few.tag)]
    assert len(set(rows)) == 7 and rows == sorted(rows)
    assert np.array_equal(sample_episodes(tasks, 7, seed=3).tag, few.tag)
    assert not np.array_equal(sample_episodes(tasks, 7, seed=4).tag, few.tag)
    assert sample_episodes(tasks, None, 0) is tasks and sample_episodes(tasks, n, 0) is tasks
    with pytest.raises(ValueError, match="episodes=0"):
        sample_episodes(tasks, 0, 0)


def test_mismatched_inputs_are_refused(tmp_path):
    policy = _policy(tmp_path / "p.msgpack", SMOKE)
    with pytest.raises(ValueError, match="teleport"):
        run_eval(policy, [BANK], ["rfusion", "teleport"], 0, tmp_path / "o")
    with pytest.raises(ValueError, match="no-vision-policy"):
        run_eval(policy, [BANK], ["rl_no_vision"], 0, tmp_path / "o")
    with pytest.raises(ValueError, match="use_vision"):  # a vision policy as the RF-only one
        run_eval(policy, [BANK], ["rl_no_vision"], 0, tmp_path / "o", no_vision_policy=policy)
    cfg = load_config(ROOT / "configs/smoke.yaml", SMOKE)
    net = QNetwork(75, (32, 32))
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE + 2)))
    header = json.loads(json.dumps({"kind": "dqn-policy", "obs_size": OBS_SIZE + 2,
                                    "num_actions": 75, "hidden": [32, 32]}))
    from rfusion_jax.config import config_hash, to_dict
    header.update(config=to_dict(cfg), config_hash=config_hash(cfg), iteration=0)
    other = save(tmp_path / "other.msgpack", {"params": params}, header)
    with pytest.raises(CheckpointError, match="obs_size"):
        run_eval(other, [BANK], ["rfusion"], 0, tmp_path / "o")
    with np.load(BANK) as z:
        arrays = dict(z)
    h = json.loads(bytes(arrays["header"]).decode())
    h["generator_version"] += 1
    arrays["header"] = np.frombuffer(json.dumps(h).encode(), np.uint8)
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(BankError, match="generator_version"):
        run_eval(policy, [tmp_path / "old.npz"], ["rfusion"], 0, tmp_path / "o")


@pytest.mark.slow
def test_retrieval_results_join_the_summary_and_the_report(evaluation, tmp_path):
    import shutil

    from agents.evaluation.report import add_retrieval
    from agents.evaluation.retrieval import picks_summary
    out = tmp_path / "out"
    shutil.copytree(evaluation[0], out)
    rng = np.random.default_rng(0)
    eps = {c: {"success": rng.random(10) < 0.8, "picks": rng.integers(1, 5, 10),
               "efficiency": rng.random(10)} for c in ("los_scattered", "nlos_one_pile")}
    (out / "retrieval").mkdir()
    np.savez(out / "retrieval" / "episodes.npz",
             **{f"{m}.{c}.{k}": v for m in ("rfusion", "vision_only") for c, e in eps.items()
                for k, v in e.items()}, **{"injected_1cm.efficiency": rng.random(20)})
    vision = {c: {"success": rng.random(10) < 0.5, "picks": rng.integers(2, 9, 10)}
              for c in eps}
    source = {"commit": "abc123", "seed": 7, "policy": "checkpoints/policy.msgpack",
              "banks": [{"path": "fresh/eval_nlos_one_pile.npz", "category": "nlos_one_pile",
                         "scenes": 10, "bank_seed": 1234, "generator_version": 1}]}
    add_retrieval(out, {"fig14": {"rfusion": {c: picks_summary(e) for c, e in eps.items()},
                                  "vision_only": {c: picks_summary(e)
                                                  for c, e in vision.items()}}, **source})
    summary = json.loads((out / "summary.json").read_text())
    for got, e in ((summary["retrieval"]["nlos_one_pile"], eps["nlos_one_pile"]),
                   (summary["retrieval"]["nlos_one_pile"]["vision_only"],
                    vision["nlos_one_pile"])):   # ours, and the baseline on the same scenes
        ok = e["success"]
        assert got["success_rate"] == pytest.approx(ok.mean())
        assert got["median_picks"] == pytest.approx(np.median(e["picks"][ok]))
        assert got["p90_picks"] == pytest.approx(np.percentile(e["picks"][ok], 90))
    rows = {r["quantity"]: r for r in json.loads((out / "report.json").read_text())["rows"]}
    for c in eps:  # each row beside the paper's own number for its scenario (Table 2, Fig. 10)
        assert rows[f"{c}: success rate"]["paper"] == RETRIEVAL["table2_successes_of_10"][c] / 10
    assert rows["mean retrieval efficiency, 1 cm injected error"]["paper"] == RETRIEVAL[
        "fig10_mean_efficiency"]["1"]
    assert (out / "report.md").read_text() == _rendered_from_the_json_alone(out, tmp_path)
    assert "RFusion median travel" in rows  # the search rows stay
    assert summary["retrieval_source"] == source   # the report says where its rows come from
    assert ("Retrieval rows (§8.3, §9.3, §9.5): commit `abc123`, policy "
            "`checkpoints/policy.msgpack`, seed 7; "
            "banks: fresh/eval_nlos_one_pile.npz: nlos_one_pile (10 scenes, bank seed 1234, "
            "generator v1).") in (out / "report.md").read_text()
