"""benchmarks/retrieval_failures.py's lower bound on the picks that uncover a target: the items
resting on it directly or transitively, from MuJoCo's contacts of the settled scene."""

import importlib.util
import math

import pytest
from test_retrieval import make_scene

from rfusion_jax.config import config_from_dict
from rfusion_jax.files import REPO_ROOT

CFG = config_from_dict({})


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location(
        "retrieval_failures", REPO_ROOT / "benchmarks" / "retrieval_failures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_uncover_picks_counts_what_rests_on_the_target_directly_or_through_others(bench):
    """A chalk box under a sponge under a toy block: 3 picks uncover the box; a block touching
    the box's side and a ball apart add none; the sponge itself needs 2, the top block 1."""
    scene, items = make_scene([("chalk_box", (0.0, 0.0, 0.02), 0.0),
                               ("sponge", (0.0, 0.0, 0.06), math.pi / 2),
                               ("toy_block", (0.01, 0.0, 0.10), 0.0),
                               ("toy_block", (0.065, 0.0, 0.02), 0.0),
                               ("tennis_ball", (0.2, -0.2, 0.033), 0.0)])
    assert [bench.uncover_picks(scene, items, t, CFG) for t in range(5)] == [3, 2, 1, 1, 1]
    on = bench.resting_on(scene, items, CFG)
    assert on[1, 0] and on[2, 1] and not on[3, 0] and not on[0, 3] and not on[0, 1]


def test_bounds_alone_list_every_scenes_uncover_picks(bench, tmp_path):
    """`--methods ""` writes only the bound, scene by scene, the same as `uncover_picks` on the
    bank's settled scenes."""
    import json

    from envs.scenes.banks import load_bank
    path = REPO_ROOT / "data" / "eval_nlos_two_piles.npz"
    assert bench.main(["--bank", str(path), "--scenes", "4", "--methods", "",
                       "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "nlos_two_piles.json").read_text())
    bank = load_bank(path)
    want = [bench.uncover_picks(bank.task(i).scene, bank.item[i], int(bank.target[i]), CFG)
            for i in range(4)]
    assert out["uncover_picks"] == want and all(isinstance(b, int) for b in want)
    assert out["scenes"] == 4 and not any(k.endswith("_summary") for k in out)
