"""Scenes: object library, settling and its check, categories, banks and the shipped banks."""

import dataclasses
import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.scenes import (
    BURIED_CATEGORIES,
    CATEGORIES,
    EVAL_CATEGORIES,
    LIBRARY,
    TRAIN,
    BankError,
    banks,
    build_model,
    check_settled,
    drops,
    generate_bank,
    generator_version,
    library,
    load_bank,
    sample_drop,
    save_bank,
    settle,
    slot_layout,
    visibility,
)
from rfusion_jax.config import load_config
from rfusion_jax.types import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
CFG = load_config(ROOT / "configs" / "default.yaml")
# Few objects and short settling: what a test can afford.
SMALL = load_config(ROOT / "configs" / "default.yaml",
                    ["scenes.train_objects=8", "scenes.eval_slots=10", "scenes.min_distractors=4",
                     "scenes.max_distractors=9", "scenes.visibility_points=32"])
SHORT = 600


def _volume(it):
    s = it.size
    if it.geom_type == GEOM_SPHERE:
        return 4 / 3 * np.pi * s[0] ** 3
    if it.geom_type == GEOM_CAPSULE:
        return np.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * np.pi * s[0] ** 3
    return 8 * np.prod(s)


def test_library_holds_a_dozen_everyday_items_of_plausible_size_mass_and_friction():
    assert len(LIBRARY) >= 12 and len({it.name for it in LIBRARY}) == len(LIBRARY)
    for it in LIBRARY:
        assert it.geom_type in (GEOM_SPHERE, GEOM_CAPSULE, GEOM_BOX), it.name  # MJX-collidable
        assert np.all(it.extents >= 0.03 - 1e-9) and np.all(it.extents <= 0.25 + 1e-9), it.name
        assert 0.01 <= it.mass <= 1.0 and 0.2 <= it.friction <= 1.2, it.name
        assert 10 <= it.mass / _volume(it) <= 3000, it.name  # sponge to steel, kg/m³
    kinds = {it.geom_type for it in LIBRARY}
    assert kinds == {GEOM_SPHERE, GEOM_CAPSULE, GEOM_BOX}


def test_model_geoms_are_the_library_items_slot_for_slot():
    drop = sample_drop(TRAIN, 3, 0, 0, SMALL)
    model = build_model(drop.items, SMALL)
    assert model.ngeom == 1 + len(drop.items) and model.geom_type[0] == mujoco.mjtGeom.mjGEOM_PLANE
    for j, k in enumerate(drop.items):
        it = LIBRARY[k]
        assert model.geom_type[1 + j] == it.geom_type == library.slot_layout(len(drop.items))[j]
        np.testing.assert_allclose(model.geom_size[1 + j][:len(it.size)], it.size)
        assert model.body_mass[1 + j] == pytest.approx(it.mass)


@pytest.mark.parametrize("category", [TRAIN, *EVAL_CATEGORIES])
def test_drops_are_deterministic_and_start_without_interpenetration(category):
    a, b = (sample_drop(category, 7, 2, 1, CFG) for _ in range(2))
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.items, b.items)
    assert not np.array_equal(a.qpos, sample_drop(category, 7, 2, 2, CFG).qpos)
    model = build_model(a.items, CFG)
    data = mujoco.MjData(model)
    data.qpos[:] = a.qpos.reshape(-1)
    mujoco.mj_forward(model, data)
    assert all(c.dist > -1e-6 for c in data.contact[:data.ncon]) if data.ncon else True
    assert (a.target == -1) == (category == TRAIN)
    if category != TRAIN:
        n = int(a.used.sum()) - 1
        assert CFG.scenes.min_distractors <= n <= CFG.scenes.max_distractors


def test_settling_check_catches_an_unsettled_and_an_interpenetrating_scene():
    drop = sample_drop(TRAIN, 0, 0, 0, SMALL)
    model = build_model(drop.items, SMALL)
    q, v = settle([model], drop.qpos.reshape(1, -1), 20, "rollout")   # still falling
    check = check_settled(model, q[0], v[0], drop.used, SMALL)
    assert not check.ok and "speed" in check.reason
    q, v = settle([model], drop.qpos.reshape(1, -1), SHORT, "rollout")
    assert check_settled(model, q[0], v[0], drop.used, SMALL).ok
    sunk = q[0].reshape(-1, 7).copy()
    sunk[0, 2] -= 0.01                                                 # 1 cm into the table
    check = check_settled(model, sunk.reshape(-1), np.zeros_like(v[0]), drop.used, SMALL)
    assert not check.ok and "penetration" in check.reason and check.max_penetration > 0.009


def _mj_scene(bank, i):
    """A MuJoCo model and data holding bank scene i's active objects at their poses."""
    layout = library.slot_layout(bank.max_objects)
    items = [k if k >= 0 else library.items_of(int(t))[0] for k, t in zip(bank.item[i], layout)]
    model = build_model(items, CFG)
    data = mujoco.MjData(model)
    q = np.zeros((bank.max_objects, 7))
    for j in range(bank.max_objects):
        if bank.active[i, j]:
            q[j, :3] = bank.pos[i, j]
            mujoco.mju_mat2Quat(q[j, 3:], bank.rot[i, j].astype(np.float64).reshape(-1))
        else:  # parked at rest far outside the workspace, as the generator does
            z, q[j, 3:] = drops._rest_pose(LIBRARY[items[j]], 0.0)
            q[j, :3] = (3.0 + 0.6 * j, 3.0, z)
    data.qpos[:] = q.reshape(-1)
    mujoco.mj_kinematics(model, data)
    return model, data


def _first_hit(model, data, origin, point):
    geomid = np.zeros(1, np.int32)
    mujoco.mj_ray(model, data, origin, point - origin, None, 1, -1, geomid)
    return int(geomid[0]) - 1   # slot, -1 for the table, -2 for nothing


def _target_points(bank, i, rng, n=24):
    t = int(bank.target[i])
    return bank.pos[i, t] + visibility._interior_points(
        rng, int(bank.geom_type[i, t]), bank.size[i, t], n) @ bank.rot[i, t].T


def _seen_from_the_camera_grid(bank, i, rng):
    """Share of the rays from the generator's camera grid (within a top-down camera's view cone)
    to fresh points inside scene i's target that MuJoCo's mj_ray finds meeting the target first."""
    model, data = _mj_scene(bank, i)
    cone = visibility.view_cone_cos(CFG)
    t = int(bank.target[i])
    return np.mean([_first_hit(model, data, c, p) == t
                    for c in visibility.camera_positions(CFG).astype(np.float64)
                    for p in _target_points(bank, i, rng)
                    if -(p - c)[2] >= cone * np.linalg.norm(p - c)])


@pytest.mark.parametrize("category", EVAL_CATEGORIES)
def test_shipped_nlos_targets_are_hidden_and_los_targets_seen_by_mujocos_ray_caster(category):
    """Independent of the generator's JAX ray caster: MuJoCo's mj_ray, other target points.

    "Every camera pose above" is the generator's grid (scenes.camera_grid per axis over the
    reach box's top and bottom), and hidden means no ray of the generator's sample of 64 target
    points: another sample may find a sliver (in 4 to 6 of the 50 scenes of each shipped NLOS
    bank, flat-cover or buried alike, grazing rays reach at most 1.4% of 24 fresh points), so
    this allows slivers below 2% in at most 5 of 20 scenes."""
    bank = load_bank(DATA / f"eval_{category}.npz", expect_category=category, cfg=CFG)
    assert bank.header["generator_version"] == generator_version(category)
    rng = np.random.default_rng(0)
    hi = CFG.workspace.reach_upper
    slivers = 0
    for i in range(20 if category.startswith("nlos") else 10):
        if category.startswith("nlos"):  # the generator's camera grid, other target points
            seen = _seen_from_the_camera_grid(bank, i, rng)
            assert seen < 0.02, (i, seen)
            slivers += seen > 0
        else:
            model, data = _mj_scene(bank, i)
            t = int(bank.target[i])
            c = np.array([bank.pos[i, t, 0], bank.pos[i, t, 1], hi[2]])
            seen = np.mean([_first_hit(model, data, c, p) == t
                            for p in _target_points(bank, i, rng)])
            assert seen >= CFG.scenes.los_visible - 0.15, (i, seen)
    assert slivers <= 5, slivers


@pytest.fixture(scope="module")
def buried_bank():
    """Two buried two-pile scenes, and the second regenerated alone, with the flat covers'
    placement disabled."""
    def no_covers(*args):
        raise AssertionError("a buried scene must not lay covers (cover_target)")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(banks, "cover_target", no_covers)
        return [generate_bank("nlos_two_piles_buried", n, 261209, SMALL, backend="rollout",
                              settle_steps=SHORT, start=start) for n, start in ((2, 0), (1, 1))]


def test_buried_scenes_are_deterministic_hidden_and_drop_the_pile_onto_the_target(buried_bank):
    """Buried NLOS scenes (generator version 3) regenerate bit for bit, lay no covers, and their
    targets are hidden from the whole camera grid by MuJoCo's mj_ray; in the drop the target
    rests on the table in its pile (`piles[0]`), one large box falls flat straight onto it and
    the rest of its pile waits for the second wave (`drop_onto`), not for `cover_target`."""
    a, again = buried_bank
    for k in banks.BANK_ARRAYS:
        np.testing.assert_array_equal(getattr(again, k)[0], getattr(a, k)[1], err_msg=k)
    assert a.header["generator_version"] == banks.GENERATOR_VERSION == 3
    rng = np.random.default_rng(1)
    for i in range(a.num_scenes):
        assert _seen_from_the_camera_grid(a, i, rng) < 0.01, i
        drop = sample_drop("nlos_two_piles_buried", 261209, i, int(a.attempts[i]), SMALL)
        np.testing.assert_array_equal(np.where(drop.used, drop.items, -1), a.item[i])
        t = drop.target
        near = [j for j in np.flatnonzero(drop.used & (drop.wave == 0)) if j != t
                and np.linalg.norm(drop.qpos[j, :2] - drop.qpos[t, :2]) < 0.05]
        assert len(near) == drops.BURIED_COVERS and drop.qpos[t, 2] < 0.05
        for c in near:   # straight above the target, lying flat (body z up)
            assert drop.qpos[c, 2] > drop.qpos[t, 2]
            assert abs(drop.qpos[c, 4]) < 1e-9 and abs(drop.qpos[c, 5]) < 1e-9
        assert np.sum(drop.wave == 1) >= 1


def _target_piles(category, n):
    """Per drop of scenes 0..n-1 (attempt 0, the shipped config): the target's distance from
    its pile's centre (m) and, in two-pile scenes, its pile's distractors (covers and second
    wave) less the other pile's."""
    dist, lead = [], []
    for i in range(n):
        d = sample_drop(category, 3, i, 0, CFG)
        t = d.target
        dist.append(float(np.linalg.norm(d.qpos[t, :2] - d.piles[0])))
        near = np.linalg.norm(d.qpos[:, :2] - d.qpos[t, :2], axis=1) < 0.05   # its covers
        mine = int(np.sum(d.used & ((d.wave == 1) | near))) - 1
        lead.append(2 * mine - (int(d.used.sum()) - 1))
    return np.array(dist), np.array(lead)


@pytest.mark.parametrize("category", ["nlos_two_piles_buried", "nlos_big_small_pile_buried"])
def test_a_buried_target_lies_anywhere_in_either_pile(category):
    """Generator version 3 lays a buried target at a drop point of its pile, N(centre, σ of the
    pile), not at the centre as the flat-cover twin does, and its pile is the larger one in
    some scenes, the smaller in others (a fair draw), so "dig the largest pile" is no shortcut."""
    dist, lead = _target_piles(category, 40)
    flat, _ = _target_piles(category.removesuffix("_buried"), 10)
    assert flat.max() < 0.04 and np.median(dist) > 0.04 and dist.max() > 0.08, dist
    assert np.any(lead > 0) and np.any(lead < 0), lead


def test_shipped_tags_sit_on_the_surface_with_tangent_dipoles():
    bank = load_bank(DATA / "train.npz", expect_category=TRAIN)
    for i in range(5):
        for j in np.flatnonzero(bank.active[i]):
            local = bank.rot[i, j].T @ (bank.tag_pos[i, j] - bank.pos[i, j])
            axis = bank.rot[i, j].T @ bank.tag_axis[i, j]
            s = bank.size[i, j].astype(np.float64)
            if bank.geom_type[i, j] == GEOM_SPHERE:
                depth, normal = s[0] - np.linalg.norm(local), local / np.linalg.norm(local)
            elif bank.geom_type[i, j] == GEOM_CAPSULE:
                axial = np.array([0, 0, np.clip(local[2], -s[1], s[1])])
                off = local - axial
                depth, normal = s[0] - np.linalg.norm(off), off / np.linalg.norm(off)
            else:  # the tag's face: 1 mm inside it (a point near an edge is nearer another)
                gaps = s - np.abs(local)
                k = int(np.argmin(np.abs(gaps - 0.001) + 1.0 * (np.abs(axis) > 1e-4)))
                depth, normal = gaps[k], np.eye(3)[k] * np.sign(local[k])
                assert np.all(gaps > 0), (i, j)
            assert depth == pytest.approx(0.001, abs=2e-4), (i, j)
            assert np.linalg.norm(axis) == pytest.approx(1.0, abs=1e-5)
            assert abs(axis @ normal) < 1e-4


def _assert_banks_equal(a, b):
    assert a.header == b.header
    for k in banks.BANK_ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


@pytest.fixture(scope="module")
def small_bank(tmp_path_factory):
    bank = generate_bank("los_one_pile", 3, 11, SMALL, backend="rollout", settle_steps=SHORT)
    path = save_bank(bank, tmp_path_factory.mktemp("banks") / "small.npz")
    return bank, path


def test_bank_round_trip_is_exact_and_tasks_stack_for_vmap(small_bank):
    bank, path = small_bank
    loaded = load_bank(path, expect_category="los_one_pile", cfg=load_config(
        ROOT / "configs" / "default.yaml", [*_small_overrides(), f"scenes.settle_steps={SHORT}"]))
    _assert_banks_equal(bank, loaded)
    assert loaded.num_scenes == 3 and loaded.category == "los_one_pile"
    batch = loaded.tasks(np.arange(3))
    assert batch.scene.pos.shape == (3, SMALL.scenes.eval_slots, 3) and batch.tag.shape == (3, 3)
    one = loaded.task(1)
    np.testing.assert_array_equal(np.asarray(one.tag), np.asarray(batch.tag[1]))
    # the bank's one slot layout travels as static structure, so the renderer runs each slot's
    # own primitive; it is exactly the geom types the arrays hold
    layout = tuple(int(t) for t in slot_layout(SMALL.scenes.eval_slots))
    assert batch.scene.slot_types == one.scene.slot_types == loaded.slot_types == layout
    np.testing.assert_array_equal(np.asarray(batch.scene.geom_type), np.tile(layout, (3, 1)))
    with pytest.raises(ValueError, match="not an active"):
        loaded.task(0, target=int(np.flatnonzero(~loaded.active[0])[0]))


def _small_overrides():
    return ["scenes.train_objects=8", "scenes.eval_slots=10", "scenes.min_distractors=4",
            "scenes.max_distractors=9", "scenes.visibility_points=32"]


def _rewrite(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(dst, **arrays)
    return dst


def _set_header(key, value):
    def change(arrays):
        h = json.loads(arrays["header"].tobytes())
        h[key] = value
        arrays["header"] = np.frombuffer(json.dumps(h).encode(), np.uint8)
    return change


@pytest.mark.parametrize("change, field", [
    (lambda a: a.pop("pos"), "pos"),
    (lambda a: a.update(rot=a["rot"][:, :-1]), "rot"),
    (lambda a: a.update(size=a["size"].astype(np.float64)), "size"),
    (lambda a: a.pop("header"), "header"),
    (_set_header("generator_version", banks.GENERATOR_VERSION + 1), "header.generator_version"),
    (_set_header("format_version", 99), "header.format_version"),
    (_set_header("count", 4), "geom_type"),
    (_set_header("category", "kitchen"), "header.category"),
    (_set_header("seed", "zero"), "header.seed"),
    (lambda a: a.update(target=np.full_like(a["target"], 99)), "target"),
])
def test_load_bank_refuses_a_malformed_file_naming_the_field(small_bank, tmp_path, change, field):
    path = _rewrite(small_bank[1], tmp_path / "bad.npz", change)
    with pytest.raises(BankError, match=f"field '{field}'") as e:
        load_bank(path)
    assert e.value.field == field


def test_load_bank_refuses_truncated_and_mismatched_files(small_bank, tmp_path):
    _, path = small_bank
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(BankError, match="field '<file>'"):
        load_bank(cut)
    with pytest.raises(BankError, match="field 'header.category'"):
        load_bank(path, expect_category="nlos_one_pile")
    with pytest.raises(BankError, match="field 'header.config_hash'"):
        load_bank(path, cfg=CFG)
    pickled = tmp_path / "pickled.npz"
    _rewrite(path, pickled, lambda a: a.update(pos=np.array([object()] * 3, dtype=object)))
    with pytest.raises(BankError, match="field '<file>'"):
        load_bank(pickled)
    with zipfile.ZipFile(path) as z:
        assert "header.npy" in z.namelist()


@pytest.mark.parametrize("category", [TRAIN, "nlos_one_pile"])
def test_regenerated_scenes_are_deterministic_and_stay_put(category):
    """Scenes regenerated from (seed, index) at a reduced step count are identical twice over,
    and settled: 100 more physics steps (0.2 s) move no active object farther than the settled
    speed bound allows (max_speed * 0.2 s = 1 cm)."""
    a = generate_bank(category, 2, 5, SMALL, backend="rollout", settle_steps=SHORT, start=3)
    b = generate_bank(category, 2, 5, SMALL, backend="rollout", settle_steps=SHORT, start=3)
    _assert_banks_equal(a, b)
    for i in range(2):
        drop = sample_drop(category, 5, 3 + i, int(a.attempts[i]), SMALL)
        np.testing.assert_array_equal(np.where(drop.used, drop.items, -1), a.item[i])
        model, data = _mj_scene(a, i)
        q, _ = settle([model], data.qpos[None].copy(), 100, "rollout")
        moved = np.linalg.norm(q[0].reshape(-1, 7)[:, :3] - a.pos[i], axis=1)[a.active[i]]
        assert moved.max() < SMALL.scenes.max_speed * 100 * SMALL.scenes.timestep, moved.max()


def test_shipped_banks_regenerate_from_their_seeds():
    """The shipped banks are what `generate_bank` makes from their headers' seeds (spot check
    of one training scene, one NLOS scene and one buried one at the full step count)."""
    for name in ("train", "eval_nlos_two_piles", "eval_nlos_big_small_pile_buried"):
        bank = load_bank(DATA / f"{name}.npz", cfg=CFG)
        h = bank.header
        i = int(np.argmin(bank.attempts))
        again = generate_bank(h["category"], 1, h["seed"], CFG, backend=h["backend"], start=i)
        assert again.header["generator_version"] == h["generator_version"] == \
            generator_version(h["category"])
        for k in ("item", "active", "target", "attempts", "geom_type"):
            np.testing.assert_array_equal(getattr(again, k)[0], getattr(bank, k)[i], err_msg=k)
        for k in ("pos", "rot", "tag_pos", "tag_axis"):
            np.testing.assert_allclose(getattr(again, k)[0], getattr(bank, k)[i], atol=1e-5,
                                       err_msg=k)


@pytest.mark.slow
def test_shipped_banks_load_and_reset_the_search_environment():
    from envs.search import SearchEnv
    env = SearchEnv(load_config(ROOT / "configs" / "smoke.yaml"))
    reset = jax.jit(jax.vmap(env.reset))
    train = load_bank(DATA / "train.npz", expect_category=TRAIN, cfg=CFG)
    assert train.num_scenes == 200 and train.max_objects == 35
    scene_idx, slots = train.episodes()
    assert len(scene_idx) == train.active.sum() > 0.85 * 7000   # §6.2: 200 x 35 episodes
    piles = []
    for category in CATEGORIES:
        bank = load_bank(DATA / f"eval_{category}.npz", expect_category=category, cfg=CFG)
        assert bank.num_scenes >= 50 and bank.max_objects == CFG.scenes.eval_slots
        n_dis = bank.active.sum(1) - 1
        assert n_dis.min() >= CFG.scenes.min_distractors and n_dis.max() <= 15
        piles.append(bank.tasks(np.arange(2)))
    tasks = jax.tree.map(lambda *x: jnp.concatenate(x), *piles)
    for batch in (train.tasks(scene_idx[:4], slots[:4]), tasks):
        n = batch.tag.shape[0]
        _, obs = reset(jax.random.split(jax.random.PRNGKey(0), n), batch)
        assert obs.shape[0] == n and bool(jnp.all(jnp.isfinite(obs)))


@pytest.mark.slow
def test_rollout_and_mjx_settle_into_physically_equivalent_piles():
    """Same drops, both backends: both settle, and piles have similar height and spread."""
    n = 6
    drops = [sample_drop(TRAIN, 1, i, 0, SMALL) for i in range(n)]
    models = [build_model(d.items, SMALL) for d in drops]
    q0 = np.stack([d.qpos.reshape(-1) for d in drops])
    stats = {}
    for backend in ("rollout", "mjx"):
        q, v = settle(models, q0, SHORT, backend)
        ok = [check_settled(m, qi, vi, d.used, SMALL).ok
              for m, d, qi, vi in zip(models, drops, q, v)]
        pos = q.reshape(n, -1, 7)[..., :3]
        stats[backend] = dict(
            settled=np.mean(ok), height=pos[..., 2].mean(), top=pos[..., 2].max(1).mean(),
            spread=np.mean([np.linalg.norm(p[:, :2] - p[:, :2].mean(0), axis=1).mean()
                            for p in pos]))
    r, m = stats["rollout"], stats["mjx"]
    assert r["settled"] >= 0.8 and m["settled"] >= 0.6, stats
    assert abs(r["height"] - m["height"]) < 0.008, stats
    assert abs(r["top"] - m["top"]) < 0.02, stats
    assert abs(r["spread"] - m["spread"]) < 0.25 * r["spread"], stats


def test_banks_record_and_are_checked_against_their_categorys_generator_version(
        buried_bank, small_bank, tmp_path):
    """Version 3 banks of a buried category load, and so do its version 2 banks; one claiming
    version 1, or a flat-cover category's (version 1) bank claiming version 2 or 3, is refused
    naming the field."""
    path = save_bank(buried_bank[0], tmp_path / "buried.npz")
    _assert_banks_equal(load_bank(path, expect_category="nlos_two_piles_buried"), buried_bank[0])
    old = dataclasses.replace(buried_bank[0], header={**buried_bank[0].header,
                                                      "generator_version": 2})
    _assert_banks_equal(load_bank(save_bank(old, tmp_path / "v2.npz")), old)
    assert [generator_version(c) for c in (TRAIN, *EVAL_CATEGORIES)] == \
        [1] * (1 + len(CATEGORIES)) + [3] * len(BURIED_CATEGORIES)
    for src, version in ((path, 1), (small_bank[1], 2), (small_bank[1], 3)):
        bad = _rewrite(src, tmp_path / "bad.npz", _set_header("generator_version", version))
        with pytest.raises(BankError, match="field 'header.generator_version'"):
            load_bank(bad)


def test_burial_measure_counts_the_items_over_a_target_and_its_depth():
    """benchmarks/burial.py on a hand-made scene: a 4 cm tall box under a 2 cm board that
    overhangs it (1 item above, 2 cm deep everywhere), a ball beside it that is not above it."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("burial", ROOT / "benchmarks" / "burial.py")
    burial = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(burial)
    f32 = lambda x: np.asarray([x], np.float32)  # noqa: E731
    bank = banks.Bank(
        header={"category": "nlos_one_pile"},
        geom_type=np.asarray([[GEOM_BOX, GEOM_BOX, GEOM_SPHERE]], np.int32),
        size=f32([[0.05, 0.03, 0.02], [0.10, 0.08, 0.01], [0.04, 0.0, 0.0]]),
        pos=f32([[0.0, 0.0, 0.02], [0.01, 0.0, 0.05], [0.2, 0.0, 0.04]]),
        rot=f32(np.tile(np.eye(3), (3, 1, 1))), active=np.ones((1, 3), bool),
        item=np.zeros((1, 3), np.int32), tag_pos=f32(np.zeros((3, 3))),
        tag_axis=f32(np.zeros((3, 3))), target=np.zeros(1, np.int32),
        attempts=np.zeros(1, np.int32))
    above, depth = burial.burial(bank, 0, 32, np.random.default_rng(0))
    assert above == 1 and depth == pytest.approx(0.02, abs=1e-6)
    board_gone = dataclasses.replace(bank, active=np.array([[True, False, True]]))
    assert burial.burial(board_gone, 0, 32, np.random.default_rng(0)) == (0, 0.0)
