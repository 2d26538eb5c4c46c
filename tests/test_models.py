"""What the ranging model changes (issue 17): the Cramér-Rao bound of the vantage points in
`env.info` against a float64 numpy Fisher inverse, re-reads against a loop, the per-method
summary and the bar per category against numpy, and `rfusion eval --compare-model channel`
end to end: both models' rows in one report, recomputed from the JSON files alone."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.evaluation.evaluate import run_eval
from agents.evaluation.models import (
    CATEGORY_GAP_BAR,
    bar_by_category,
    bound_by_vantage,
    efficiency,
    model_summary,
)
from agents.evaluation.report import render_report
from agents.search.dqn import QNetwork, save_policy
from envs.scenes import load_bank
from envs.search import OBS_SIZE, SearchEnv, action_grid
from rfusion_jax.config import load_config
from rfusion_jax.tof import hop_frequencies

ROOT = Path(__file__).resolve().parents[1]
C = 299_792_458.0
BANKS = [ROOT / "data/eval_los_scattered.npz", ROOT / "data/eval_nlos_one_pile.npz"]


def _task():
    bank = load_bank(BANKS[1])
    return jax.tree.map(lambda x: x[0], bank.tasks(*(x[:1] for x in bank.episodes())))


def _bound_reference(tag, tx, rx, sigma, valid):
    """(3,) float64 √diag((Jᵀ Σ⁻¹ J)⁻¹), J_i = unit(p − tx_i) + unit(p − rx_i)."""
    u = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    jac = (u(tag - tx) + u(tag - rx))[valid]
    fisher = jac.T @ np.diag(1.0 / sigma[valid] ** 2) @ jac
    return np.sqrt(np.diag(np.linalg.inv(fisher)))


def _channel_sigma_reference(freqs, snr_db, integration_db):
    """σ² = c² / (8π² Σ_k SNR (f_k − f̄)²) at one SNR for every hop (float64)."""
    snr = 10.0 ** ((snr_db + integration_db) / 10.0)
    spread = np.sum((freqs - freqs.mean()) ** 2)
    return C / np.sqrt(8.0 * np.pi**2 * snr * spread)


def _filled_state(env, seed, n_read):
    """A state whose first `n_read` slots hold random vantage points around the tag."""
    rng = np.random.default_rng(seed)
    task = _task()
    t_max = env.cfg.env.max_vantage_points
    s = env.blank_state(task, jnp.zeros(3), jnp.zeros(()))
    tag = np.asarray(task.tag, np.float64)
    wrists = tag + rng.uniform([-0.3, -0.3, 0.2], [0.3, 0.3, 0.5], (t_max, 3))
    valid = (np.arange(t_max) < n_read) & (rng.uniform(size=t_max) > 0.15)
    valid[:3] = True
    snr = rng.uniform(5.0, 25.0, t_max)
    return tag, s.replace(t=jnp.int32(n_read), wrists=jnp.asarray(wrists, jnp.float32),
                          tx=jnp.asarray(wrists + [0.03, 0, 0], jnp.float32),
                          rx=jnp.asarray(wrists - [0.03, 0, 0], jnp.float32),
                          snr_db=jnp.asarray(snr, jnp.float32), valid=jnp.asarray(valid))


@pytest.mark.parametrize("model", ["gaussian", "channel"])
@pytest.mark.parametrize("seed", range(4))
def test_info_bound_is_the_numpy_fisher_inverse_of_the_read_vantage_points(model, seed):
    cfg = load_config(ROOT / "configs/smoke.yaml", [f"rf.model={model}"])
    env = SearchEnv(cfg)
    n_read = 4 + seed
    tag, s = _filled_state(env, seed, n_read)
    info = jax.jit(env.info)(s)
    tx, rx = np.asarray(s.tx, np.float64), np.asarray(s.rx, np.float64)
    read = np.asarray(s.valid) & (np.arange(len(s.valid)) < n_read)
    if model == "gaussian":
        sigma = np.full(len(read), cfg.rf.sigma)
    else:
        sigma = _channel_sigma_reference(hop_frequencies(cfg.channel),
                                         np.asarray(s.snr_db, np.float64),
                                         cfg.channel.integration_db)
        assert np.all(sigma < 0.01)  # thermal noise alone: millimetres at these SNRs
    ref = _bound_reference(tag, tx, rx, sigma, read)
    np.testing.assert_allclose(info["crlb_xyz"], ref, rtol=2e-3)
    assert float(info["crlb"]) == pytest.approx(np.linalg.norm(ref), rel=2e-3)
    ref_delta = _bound_reference(tag, tx, rx, np.full(len(read), cfg.rf.sigma), read)
    assert float(info["crlb_delta"]) == pytest.approx(np.linalg.norm(ref_delta), rel=2e-3)


@pytest.mark.parametrize("seed", range(4))
def test_bound_is_infinite_along_an_axis_two_vantage_points_leave_free(seed):
    env = SearchEnv(load_config(ROOT / "configs/smoke.yaml"))
    _, s = _filled_state(env, seed, 2)
    info = env.info(s.replace(valid=s.valid & (jnp.arange(s.valid.shape[0]) < 2)))
    assert not np.isfinite(float(info["crlb"]))


@pytest.mark.parametrize("seed", range(3))
def test_rereads_are_the_moves_that_leave_the_wrist_where_it_was(seed):
    cfg = load_config(ROOT / "configs/smoke.yaml", ["env.max_vantage_points=12",
                                                    "env.start_points=2"])
    env = SearchEnv(cfg)
    rng = np.random.default_rng(seed)
    wrists = rng.uniform(-0.2, 0.2, (12, 3))
    for i in rng.choice(np.arange(1, 12), 5, replace=False):  # stay: the same pose again
        wrists[i] = wrists[i - 1]
    t = int(rng.integers(3, 13))
    s = env.blank_state(_task(), jnp.zeros(3), jnp.zeros(())).replace(
        t=jnp.int32(t), wrists=jnp.asarray(wrists, jnp.float32))
    info = env.info(s)
    stays = sum(np.array_equal(wrists[i], wrists[i - 1]) for i in range(2, t))
    assert int(info["moves"]) == t - 2
    assert int(info["rereads"]) == stays


def test_the_grids_centre_is_the_one_action_that_stays():
    cfg = load_config(ROOT / "configs/smoke.yaml")
    grid = np.asarray(action_grid(cfg))
    assert np.sum(np.all(grid == 0, axis=1)) == 1
    env = SearchEnv(cfg)
    wrist = 0.5 * (np.asarray(cfg.workspace.reach_lower) + np.asarray(cfg.workspace.reach_upper))
    moved = np.asarray(jax.vmap(env.clip_to_reach)(wrist + grid)) - wrist
    assert np.sum(np.linalg.norm(moved, axis=1) < 1e-6) == 1


@pytest.mark.parametrize("seed", range(3))
def test_model_summary_is_numpy_on_the_episodes(seed):
    rng = np.random.default_rng(seed)
    n = 40
    info = {"moves": rng.integers(0, 10, n), "rereads": rng.integers(0, 3, n),
            "error": rng.uniform(0.001, 0.05, n), "crlb": rng.uniform(0.002, 0.03, n),
            "crlb_delta": rng.uniform(0.002, 0.03, n)}
    info["rereads"] = np.minimum(info["rereads"], info["moves"])
    s = model_summary(info)
    assert s["reread_fraction"] == pytest.approx(info["rereads"].sum() / info["moves"].sum())
    assert s["median_crlb_m"] == pytest.approx(np.median(info["crlb"]))
    assert s["efficiency"] == pytest.approx(np.median(info["crlb"] / info["error"]))
    assert s["efficiency_delta"] == pytest.approx(np.median(info["crlb_delta"] / info["error"]))
    none = model_summary({**info, "moves": np.zeros(n, int), "rereads": np.zeros(n, int),
                          "crlb": np.full(n, np.inf)})
    assert none["reread_fraction"] is None and none["median_crlb_m"] is None
    json.dumps(none, allow_nan=False)
    assert efficiency(np.array([1.0]), np.array([0.0]))[0] == np.inf


def test_bar_per_category_is_numpy_medians_with_the_issues_thresholds():
    rng = np.random.default_rng(0)
    cats = np.repeat(["los_scattered", "nlos_one_pile", "nlos_two_piles"], 30)
    arr_err = rng.uniform(0.005, 0.02, 90)
    rf_err = arr_err + np.where(cats == "nlos_one_pile", 0.012, 0.001)  # one category far off
    infos = {"array": {"error": arr_err, "travelled": rng.uniform(2.0, 2.6, 90)},
             "rfusion": {"error": rf_err, "travelled": rng.uniform(0.9, 1.1, 90)}}
    rows = {r["category"]: r for r in bar_by_category(infos, cats)}
    assert list(rows) == ["pooled", "los_scattered", "nlos_one_pile", "nlos_two_piles"]
    for c in ("los_scattered", "nlos_one_pile"):
        sel = cats == c
        gap = np.median(rf_err[sel]) - np.median(arr_err[sel])
        assert rows[c]["error_gap_m"] == pytest.approx(gap)
        assert rows[c]["met"] == (gap <= CATEGORY_GAP_BAR)
        ratio = np.median(infos["array"]["travelled"][sel]) / np.median(
            infos["rfusion"]["travelled"][sel])
        assert rows[c]["travel_ratio"] == pytest.approx(ratio)
        lo, hi = rows[c]["error_gap_ci95"]
        assert lo <= rows[c]["error_gap_m"] <= hi
    assert rows["pooled"]["n"] == 90 and not rows["nlos_one_pile"]["met"]
    assert rows["los_scattered"]["met"]
    assert bar_by_category({"array": infos["array"]}, cats) == []


def test_bound_by_vantage_points_is_numpy_medians_at_fig8s_columns():
    rng = np.random.default_rng(1)
    n, t = 20, 8
    steps = {"vantage_points": np.tile(np.arange(1, t + 1), (n, 1)),
             "error": rng.uniform(0.0, 0.3, (n, t)), "crlb": rng.uniform(0.0, 0.3, (n, t)),
             "crlb_delta": rng.uniform(0.0, 0.3, (n, t))}
    steps["crlb"][:, 2] = np.inf  # three vantage points that leave an axis free
    got = bound_by_vantage(steps)
    assert got["vantage_points"] == list(range(3, t + 1)) and got["n"] == n
    np.testing.assert_allclose(got["median_error_m"], np.median(steps["error"][:, 2:], 0))
    np.testing.assert_allclose(got["median_crlb_delta_m"],
                               np.median(steps["crlb_delta"][:, 2:], 0))
    assert got["median_crlb_m"][0] is None
    np.testing.assert_allclose(got["median_crlb_m"][1:], np.median(steps["crlb"][:, 3:], 0))


# --- end to end: both models in one report --------------------------------------------------

SMOKE = ["env.max_vantage_points=10", "train.hidden=[16, 16]"]


def test_compare_model_evaluates_the_same_episodes_under_both_models_in_one_report(tmp_path):
    """`--compare-model` end to end, on the array scan alone (two compiles, where every method
    would take the suite two minutes): the same episodes and keys under the channel model in
    OUT/channel, each model's own summary, and one report rendered from the JSON files alone.
    The bar per category and the bound by vantage points are checked against numpy above."""
    cfg = load_config(ROOT / "configs/smoke.yaml", SMOKE)
    net = QNetwork(75, (16, 16))
    policy = save_policy(tmp_path / "p.msgpack", net,
                         net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE))), cfg, 0)
    out = tmp_path / "out"
    result = run_eval(policy, BANKS, ["array"], 2, out, orientation_scenes=0, episodes=2,
                      compare_model="channel")
    assert result["rf_model"] == "gaussian" and result["compare"]["model"] == "channel"
    other = json.loads((out / "channel" / "summary.json").read_text())
    assert other["rf_model"] == "channel" and other["overrides"][-1] == "rf.model=channel"
    ep, ep_c = np.load(out / "episodes.npz"), np.load(out / "channel" / "episodes.npz")
    np.testing.assert_array_equal(ep["array.start_wrist"], ep_c["array.start_wrist"])
    assert not np.array_equal(ep["array.error"], ep_c["array.error"])  # other readings
    for res, e in ((result, ep), (other, ep_c)):
        r = res["methods"]["array"]
        assert r["moves"] == int(e["array.moves"].sum())
        bound = np.median(e["array.crlb"])
        assert r["median_crlb_m"] == (pytest.approx(bound) if np.isfinite(bound) else None)
    md = (out / "report.md").read_text()
    assert "## Two ranging models: gaussian beside channel" in md
    alone = tmp_path / "json_only"
    (alone / "channel").mkdir(parents=True)
    for f in [*out.glob("*"), *(out / "channel").glob("*")]:
        if f.is_file() and f.suffix != ".npz":
            (alone / f.relative_to(out)).write_bytes(f.read_bytes())
    assert render_report(alone) == md


def test_compare_model_refuses_the_policys_own_model_and_a_lone_compare_policy(tmp_path):
    cfg = load_config(ROOT / "configs/smoke.yaml", SMOKE)
    net = QNetwork(75, (16, 16))
    policy = save_policy(tmp_path / "p.msgpack", net,
                         net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE))), cfg, 0)
    with pytest.raises(ValueError, match="already has rf.model = gaussian"):
        run_eval(policy, BANKS, ["array"], 0, tmp_path / "o", compare_model="gaussian")
    with pytest.raises(ValueError, match="needs --compare-model"):
        run_eval(policy, BANKS, ["array"], 0, tmp_path / "o", compare_policy=policy)
    assert not (tmp_path / "o").exists()
