"""Ordered multi-item retrieval (issue 21, §2): a resumed localization round recounts its carried
readings (against float64 numpy), a lift frees the retrieved item's voxels and keeps what is
still there, a later tag's readings survive a retrieval that leaves it unmoved, two items come
out in the given order, and the command line refuses bad lists and broken banks in one line."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_retrieval import INTR, QUIET_RF, depth_planner, make_scene, view

import rfusion_cli
from agents.evaluation.ordered import choose_targets, ordered_summary, parse_targets
from agents.evaluation.ordered_report import ordered_report_lines
from envs.ordered import Memory, OrderedEnv, run_ordered
from envs.retrieval import RetrievalEnv
from envs.scenes import load_bank
from envs.search import SearchEnv, Task
from rfusion_jax.cloud import voxel_centres
from rfusion_jax.config import load_config
from rfusion_jax.files import REPO_ROOT
from rfusion_jax.types import RangeReading
from rfusion_jax.verify import reading_changed

SMOKE = load_config([REPO_ROOT / "configs/default.yaml", REPO_ROOT / "configs/smoke.yaml"])
QUIET = dataclasses.replace(SMOKE, rf=QUIET_RF)


@pytest.fixture(scope="module")
def envs():
    senv = SearchEnv(QUIET)
    return senv, OrderedEnv(RetrievalEnv(QUIET, INTR), senv)


@pytest.fixture(scope="module")
def rounds(envs):
    """`SearchEnv.resume` of the smoke search, jitted once for the module."""
    return jax.jit(envs[0].resume)


@pytest.mark.parametrize("seed", range(4))
def test_reading_changed_against_numpy(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.3, 1.5, 2)
    va, vb = rng.uniform(size=2) < 0.8
    tol = rng.uniform(0.01, 0.2)
    got = reading_changed(RangeReading(jnp.float32(a), jnp.float32(10.0), jnp.asarray(va)),
                          RangeReading(jnp.float32(b), jnp.float32(10.0), jnp.asarray(vb)), tol)
    assert bool(got) == (not (va and vb) or abs(float(np.float32(a)) - float(np.float32(b)))
                         > tol)


def test_resume_recounts_the_carried_readings(envs, rounds):
    """Eq. 2 over the carried valid readings plus the first new one, in float64 numpy: each
    voxel's violation count; the carried slots are kept and the new reading follows them."""
    senv, _ = envs
    scene, items = make_scene([("chalk_box", (0.05, -0.1, 0.02), 0.0)])
    tag = np.array([0.05, -0.1, 0.03], np.float32)
    task = Task(scene=jax.tree.map(jnp.asarray, scene), tag=jnp.asarray(tag),
                tag_axis=jnp.array([1.0, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    t_max, n = QUIET.env.max_vantage_points, 3
    tx = rng.uniform(-0.3, 0.3, (t_max, 3)) + [0, 0, 0.5]
    rx = tx + [0.05, 0, 0]
    rt = np.linalg.norm(tag - tx, axis=1) + np.linalg.norm(tag - rx, axis=1)
    rt[1] += 0.3                                          # one reading violates at the tag
    valid = np.array([True, True, False] + [False] * (t_max - n))
    prior = senv.blank_state(None, jnp.array([0.0, 0.0, 0.45]), jnp.float32(0.0)).replace(
        t=jnp.int32(n), tx=jnp.asarray(tx, jnp.float32), rx=jnp.asarray(rx, jnp.float32),
        round_trip=jnp.asarray(rt, jnp.float32), valid=jnp.asarray(valid))
    s, obs = rounds(jax.random.PRNGKey(0), task, prior)
    assert int(s.t) == n + 1 and np.isfinite(np.asarray(obs)).all()
    np.testing.assert_array_equal(np.asarray(s.valid[:n]), valid[:n])
    p = np.asarray(voxel_centres(senv.grid), float)
    all_tx = np.concatenate([tx[:n], np.asarray(s.tx[n:n + 1], float)])
    all_rx = np.concatenate([rx[:n], np.asarray(s.rx[n:n + 1], float)])
    all_rt = np.concatenate([rt[:n], np.asarray(s.round_trip[n:n + 1], float)])
    all_ok = np.concatenate([valid[:n], np.asarray(s.valid[n:n + 1])])
    d = (np.linalg.norm(p[:, None] - all_tx[None], axis=-1)
         + np.linalg.norm(p[:, None] - all_rx[None], axis=-1))
    want = ((np.abs(d - all_rt[None]) > senv.tolerance) & all_ok[None]).sum(1)
    got = np.asarray(s.violations)
    near = np.abs(np.abs(d - all_rt[None]) - senv.tolerance).min(1) < 1e-4   # float32 ties
    np.testing.assert_array_equal(got[~near], want[~near])


def test_a_lift_frees_the_retrieved_items_voxels_and_keeps_the_rest():
    """A cloud wrongly carved everywhere (a re-settle moved things into seen-free space), a
    lift next to a remaining sponge and a view from above (2 cm voxels): within the radius the
    cloud is restored and carved again, so the sponge's voxels are possible and those where the
    lifted box stood (above the carving margin) free; beyond the radius it is as it was."""
    fine = dataclasses.replace(QUIET, fusion=dataclasses.replace(QUIET.fusion, voxel_size=0.02),
                               camera=dataclasses.replace(QUIET.camera, width=64, height=40))
    senv = SearchEnv(fine)
    oenv = OrderedEnv(RetrievalEnv(fine, INTR), senv)
    scene, _ = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                           ("sponge", (0.12, 0.0, 0.02), 0.0)])
    scene = scene.replace(active=np.asarray(scene.active) & (np.arange(8) != 0))  # lifted
    memory = Memory(plane=np.asarray([0.0, 0.0, 1.0, 0.0], np.float32),
                    possible=np.zeros(senv.grid.num_voxels, bool), readings={})
    after = oenv.refresh(jax.random.PRNGKey(0), memory, scene, [np.zeros(2)],
                         np.array([0.0, 0.0, 0.4]), 0.0).possible
    p = np.asarray(voxel_centres(senv.grid), float)
    size = np.asarray(scene.size)

    def inside(j, pad=0.0):
        return np.all(np.abs(p - np.asarray(scene.pos[j])) <= size[j] + pad, axis=1)
    margin = 0.5 * np.sqrt(3) * 0.02                      # cloud.carve_margin
    box = inside(0) & (p[:, 2] > margin)
    near = np.linalg.norm(p[:, :2], axis=1) <= fine.retrieval.resettle_radius
    sponge = inside(1, -1e-3) & near
    assert sponge.sum() >= 8 and after[sponge].all()          # what the pile still holds
    assert box.sum() >= 8 and not after[box].any()            # where the box was: free
    far = np.linalg.norm(p[:, :2], axis=1) > fine.retrieval.resettle_radius + 1e-4  # no ties
    assert not after[far].any()                               # beyond the radius: as it was


def oracle_search(senv, resume):
    """A localization round of one vantage point (above the workspace centre when nothing is
    carried: `resume` of a blank prior, so that one program serves both), ending on the tag."""
    blank = senv.blank_state(None, jnp.array([0.0, 0.0, 0.45]), jnp.float32(0.0))

    def search(key, task, prior):
        s = resume(key, task, blank if prior is None else prior)[0]
        return s.replace(estimate=jnp.asarray(task.tag))
    return search


def _tags_along_x(scene):
    """Every item's tag at its centre (the first item's 3 cm up), dipoles along x, and the task
    of the first item."""
    tags = np.asarray(scene.pos, np.float32).copy()
    tags[0, 2] = 0.03
    axes = np.tile(np.array([1.0, 0.0, 0.0], np.float32), (len(tags), 1))
    return tags, axes, Task(scene=scene, tag=tags[0], tag_axis=axes[0])


def test_two_items_come_out_in_order_and_the_second_starts_from_valid_readings(envs, rounds):
    """A chalk box under a sponge, then a tennis ball away from the pile: the box comes out
    after the sponge is set aside, then the ball; the ball's round starts from its reading
    taken while the box was localized (the ball did not move)."""
    senv, oenv = envs
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.0, 0.0, 0.06), 0.0),
                               ("tennis_ball", (0.2, -0.25, 0.033), 0.0)])
    tags, axes, task = _tags_along_x(scene)
    out, events = run_ordered(oenv, jax.random.PRNGKey(1), task, items, tags, axes, [0, 2],
                              oracle_search(senv, rounds), view, depth_planner())
    held = [[e["held"] for e in ev if e["kind"] == "grasp"] for ev in events]
    assert held == [[1, 0], [2]]
    assert [r["success"] for r in out] == [True, True]
    assert [r["picks"] for r in out] == [2, 1]
    assert out[0]["carried"] == 0 and out[1]["carried"] == 1
    assert out[1]["vantage_points"] == 1 and not out[1]["set_aside_known"]
    assert out[1]["missed_moves"] == 0


def test_a_later_item_lifted_with_its_tag_unreadable_is_recognised_from_beside(envs, rounds):
    """The sponge on the chalk box is the list's second item; lifted off the box, its tag (its
    dipole along x, across the antennas of the gripper closing along y: unreadable there) is
    checked from beside the pile as the target's would be, so it is put aside known and its
    turn costs one pick (issue 21: nlos_one_pile scenes 0 and 5 of the s191219 bank lost such
    items)."""
    senv, oenv = envs
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.0, 0.0, 0.06), 0.0)])
    tags, axes, task = _tags_along_x(scene)
    out, events = run_ordered(oenv, jax.random.PRNGKey(1), task, items, tags, axes, [0, 1],
                              oracle_search(senv, rounds), view, depth_planner())
    assert [e["held"] for e in events[0] if e["kind"] == "grasp"] == [1, 0]
    assert [r["success"] for r in out] == [True, True]
    assert out[1]["set_aside_known"] and out[1]["picks"] == 1


def test_targets_are_the_designated_one_then_seeded_others():
    bank = load_bank(REPO_ROOT / "data/eval_nlos_one_pile.npz")
    got = choose_targets(bank, 3, 3, 0)
    assert got[0] == int(bank.target[3]) and len(set(got)) == 3
    assert all(bank.active[3, s] for s in got) and got == choose_targets(bank, 3, 3, 0)
    others = [int(s) for s in np.flatnonzero(bank.active[3]) if s != got[0]]
    draw = np.random.default_rng([0, 3]).choice(len(others), 2, replace=False)
    assert got[1:] == [others[int(j)] for j in draw]


@pytest.mark.parametrize("value, message", [("0", "--targets must be at least 1, got 0"),
                                            ("1.5", "--targets must be a whole number of items, "
                                                    "got '1.5'"),
                                            ("99", "--targets 99: scene 0 of ")])
def test_eval_refuses_a_bad_targets_value_in_one_line(tmp_path, capsys, value, message):
    bank = REPO_ROOT / "data/eval_los_scattered.npz"
    code = rfusion_cli.main(["eval", "--retrieval", "--targets", value, "--bank", str(bank),
                             "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err
    if value == "99":
        assert f"holds only {int(load_bank(bank).active[0].sum())} items" in err
    with pytest.raises(ValueError, match="--targets"):
        parse_targets(value) if value != "99" else parse_targets("-1")


def test_eval_refuses_a_broken_bank_with_the_loaders_error(tmp_path, capsys):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a bank at all")
    with pytest.raises(ValueError) as loader:
        load_bank(broken)
    code = rfusion_cli.main(["eval", "--retrieval", "--targets", "2", "--bank", str(broken),
                             "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == f"rfusion eval: error: {loader.value}"


def test_demo_refuses_a_bad_targets_value_in_one_line(tmp_path, capsys):
    code = rfusion_cli.main(["demo", "--targets", "two", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.strip() == ("rfusion demo: error: --targets must be a whole number "
                                         "of items, got 'two'")


def test_the_reports_ordered_section_gives_each_items_medians_over_its_successes_both_ways():
    rng = np.random.default_rng(5)
    eps = {mode: {"success": rng.random((9, 3)) < 0.8, "picks": rng.integers(1, 5, (9, 3)),
                  "travel": rng.uniform(0.2, 2.0, (9, 3)),
                  "vantage_points": rng.integers(1, 9, (9, 3))} for mode in ("reuse", "scratch")}
    eps["scratch"]["success"][:, 2] = False  # an item that never succeeds from scratch: no medians
    ordered = {"targets": 3, "seed": 4, "banks": [
        {"path": "b.npz", "category": "nlos_one_pile", "scenes": 9, "bank_seed": 7,
         "generator_version": 1}],
        "categories": {"nlos_one_pile": {m: ordered_summary(e) for m, e in eps.items()}}}
    rows = [r for r in ordered_report_lines(ordered) if r.startswith("| ") and "---" not in r][1:]
    assert len(rows) == 3
    for k, row in enumerate(rows):
        cells = [c.strip() for c in row.strip("|").split("|")]
        want = []
        for key, f in (("success", "{:.0%}"), ("picks", "{:.1f}"), ("travel", "{:.2f} m"),
                       ("vantage_points", "{:.0f}")):
            both = []
            for m in ("reuse", "scratch"):
                ok = eps[m]["success"][:, k]
                v = ok.mean() if key == "success" else (
                    np.median(eps[m][key][ok, k]) if ok.any() else None)
                both.append("–" if v is None else f.format(v))
            want.append(" / ".join(both))
        assert cells[3:] == [str(k + 1), *want]
    whole = [f"{eps[m]['success'].all(axis=1).mean():.0%}" for m in ("reuse", "scratch")]
    assert rows[0].split("|")[3].strip() == " / ".join(whole)
