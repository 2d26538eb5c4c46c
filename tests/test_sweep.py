"""`rfusion sweep` on the smoke config: 2 seeds x 2 learning rates in one compile, its files,
the best config, resume, and bad grids refused before any compile."""

import csv
import json
from pathlib import Path

import pytest

import agents.search.sweep as sweep
import rfusion_cli
from agents.search.sweep import run_sweep, with_settings
from rfusion_jax.config import config_hash, load_config

ROOT = Path(__file__).resolve().parents[1]
# The bar's array scan needs 10 vantage points; the smoke config has 6.
SETS = ["train.log_interval=5", "env.max_vantage_points=10"]
CFG = load_config(ROOT / "configs/smoke.yaml", SETS)
GRID = ["train.learning_rate=1e-3,1e-2"]


def _counting(traces: dict):
    """`make_train` whose `init` and `run` count the times they are traced."""
    make_train = sweep.make_train

    def counted(*args, **kwargs):
        train = make_train(*args, **kwargs)
        init, run = train.init, train.run

        def count(name, fn):
            def traced(*a):
                traces[name] = traces.get(name, 0) + 1
                return fn(*a)
            return traced
        train.init, train.run = count("init", init), count("run", run)
        return train
    return counted


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    traces: dict = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep, "make_train", _counting(traces))
        doc = run_sweep(CFG, GRID, 2, out, eval_episodes=1)
    return out, doc, traces


@pytest.mark.slow  # the module's sweep: compiles training and evaluation
def test_seeds_and_learning_rates_train_in_one_compile(swept):
    _, doc, traces = swept
    assert traces == {"init": 1, "run": 1}  # 4 chunks of 5 iterations, one compiled program
    (group,) = doc["groups"].values()
    runs = group["runs"]
    assert [(r["settings"]["train.learning_rate"], r["seed"]) for r in runs] == [
        (1e-3, 0), (1e-3, 1), (1e-2, 0), (1e-2, 1)]
    assert all([p["iteration"] for p in r["curve"]] == [5, 10, 15, 20] for r in runs)
    # the learning rate is traced, not ignored: same seed, another rate, another run
    assert runs[0]["curve"][-1] != runs[2]["curve"][-1]
    for r in runs:
        m = r["metrics"]
        assert 0 < m["median_error_m"] < 1 and m["median_travel_m"] > 0
        assert 0 <= m["success_rate"] <= 1 and isinstance(m["bar_met"], bool)
        assert m["travel_ratio"] == pytest.approx(
            group["array"]["median_travel_m"] / m["median_travel_m"])


@pytest.mark.slow  # the module's sweep: compiles training and evaluation
def test_sweep_files_are_written_and_load(swept):
    out, doc, _ = swept
    assert json.loads((out / "sweep.json").read_text()) == doc
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert [(float(r["train.learning_rate"]), int(r["seed"])) for r in rows] == [
        (1e-3, 0), (1e-3, 1), (1e-2, 0), (1e-2, 1)]
    assert {"median_error_m", "median_travel_m", "success_rate", "travel_ratio",
            "error_gap_m", "bar_met"} <= set(rows[0])
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [c["seeds"] for c in doc["combinations"]] == [2, 2]
    best = doc["best"]
    assert best in doc["combinations"]
    loaded = load_config(out / "best.yaml")  # what `rfusion train --config` reads
    assert config_hash(loaded) == config_hash(with_settings(CFG, best["settings"]))
    assert loaded.train.learning_rate == best["settings"]["train.learning_rate"]


@pytest.mark.slow  # the module's sweep: compiles training and evaluation
def test_resume_skips_finished_groups_and_refuses_another_sweep(swept):
    out, doc, _ = swept
    traces: dict = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep, "make_train", _counting(traces))
        assert run_sweep(CFG, GRID, 2, out, resume=True, eval_episodes=1) == doc
        assert traces == {}  # nothing trained again
        with pytest.raises(FileExistsError, match="--resume"):
            run_sweep(CFG, GRID, 2, out, eval_episodes=1)
        with pytest.raises(ValueError, match="'seeds' differs"):
            run_sweep(CFG, GRID, 3, out, resume=True, eval_episodes=1)


@pytest.mark.parametrize("grid, named", [
    ("train.lerning_rate=1e-3,1e-2", "train.lerning_rate"),  # unknown key
    ("train.num_envs=4,four", "'four'"),                     # a value of the wrong type
    ("reward.beta=-1,1", "reward.beta"),                     # out of range
    ("train.learning_rate=", "no values for train.learning_rate"),  # an empty list
    ("train.learning_rate=1e-3,,1e-2", "an empty value"),
    ("train.learning_rate", "'train.learning_rate'"),          # malformed
    ("train.seed=0,1", "--seeds"),
])
def test_a_bad_grid_is_refused_by_name_before_any_compile(tmp_path, capsys, monkeypatch, grid,
                                                          named):
    monkeypatch.setattr(sweep, "make_train", lambda *a, **k: pytest.fail("compiled"))
    argv = ["sweep", "--config", str(ROOT / "configs/smoke.yaml"), "--grid", grid,
            "--out", str(tmp_path / "s")]
    for s in SETS:
        argv += ["--set", s]
    assert rfusion_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err and err.startswith("rfusion sweep: error")
    assert not (tmp_path / "s").exists()
