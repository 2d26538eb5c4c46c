"""Scene banks: `generate_bank`, `save_bank`, `load_bank` (versioned `.npz` with a JSON header and
a checksum, no pickle), and `Bank.task` / `Bank.tasks`, which give `envs.search.Task`s."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import numpy as np

from envs.scenes.convert import scene_from_mujoco
from envs.scenes.drops import (
    BURIED_CATEGORIES,
    EVAL_CATEGORIES,
    TRAIN,
    Drop,
    category_code,
    cover_target,
    drop_onto,
    drop_rng,
    num_slots,
    sample_drop,
)
from envs.scenes.library import LIBRARY, slot_materials
from envs.scenes.physics import build_model, check_settled, default_backend, in_workspace, settle
from envs.scenes.tags import surface_tag
from envs.scenes.visibility import camera_positions, target_visibility
from rfusion_jax.files import (
    CHECKSUM_FIELD,
    checksum_problem,
    read_npz,
    with_checksum,
    write_atomic,
)
from rfusion_jax.types import (
    Scene,
    static_slot_types,
    with_slot_types,
)

GENERATOR_VERSION = 3   # bump whenever the library, sampling or settling changes a bank's bytes
BANK_FORMAT = "rfusion-scene-bank"
BANK_FORMAT_VERSION = 2  # 2: the header carries `sha256` over the header and every array
BANK_LEGACY_VERSIONS = (1,)  # read without a checksum: banks written before checksums existed


def generator_version(category: str) -> int:
    """The generator version a category's new banks record: 3 for the buried NLOS categories
    (version 2 buried them at the pile centre under two flat boxes dropped onto the target,
    version 3 anywhere in either pile under one box and the rest of its pile), 1 for `TRAIN`
    and the five Fig. 7 categories, whose drops versions 2 and 3 leave bit for bit as they were
    (so the shipped banks regenerate)."""
    category_code(category)
    return GENERATOR_VERSION if category in BURIED_CATEGORIES else 1


def loadable_versions(category: str) -> tuple[int, ...]:
    """The generator versions `load_bank` accepts for a category: its own and, for the buried
    categories, version 2 (their banks still load, and regenerate only with that version's
    code)."""
    return (2, GENERATOR_VERSION) if category in BURIED_CATEGORIES else (
        generator_version(category),)


class BankError(ValueError):
    """A scene bank file is malformed or does not match what the caller expects."""

    def __init__(self, path, field: str, why: str):
        self.path, self.field, self.why = str(path), field, why
        super().__init__(f"scene bank {path}: field '{field}': {why}")


def bank_config_hash(cfg) -> str:
    """Hash of the config sections a bank depends on: workspace, camera and scenes."""
    from rfusion_jax.config import to_dict
    blob = json.dumps({k: to_dict(getattr(cfg, k)) for k in ("workspace", "camera", "scenes")},
                      sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# name -> (dtype, shape with N = scenes, M = slots)
BANK_ARRAYS = {
    "geom_type": (np.int32, ("N", "M")),
    "size": (np.float32, ("N", "M", 3)),
    "pos": (np.float32, ("N", "M", 3)),
    "rot": (np.float32, ("N", "M", 3, 3)),
    "active": (np.bool_, ("N", "M")),
    "item": (np.int32, ("N", "M")),
    "tag_pos": (np.float32, ("N", "M", 3)),
    "tag_axis": (np.float32, ("N", "M", 3)),
    "target": (np.int32, ("N",)),
    "attempts": (np.int32, ("N",)),
}
_HEADER = {"format": str, "format_version": int, "generator_version": int, "category": str,
           "seed": int, "start": int, "count": int, "max_objects": int, "settle_steps": int,
           "backend": str, "config_hash": str, "library": list}


@dataclasses.dataclass(frozen=True)
class Bank:
    """Settled scenes of one category in `max_objects` slots (numpy arrays, see `BANK_ARRAYS`).

    Every used slot carries a tag (`tag_pos`, `tag_axis`): a training scene's target may be any
    active slot (`target` = -1); an evaluation scene has a designated `target` slot.
    """

    header: dict
    geom_type: np.ndarray
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    active: np.ndarray
    item: np.ndarray
    tag_pos: np.ndarray
    tag_axis: np.ndarray
    target: np.ndarray
    attempts: np.ndarray

    @property
    def category(self) -> str:
        return self.header["category"]

    @property
    def num_scenes(self) -> int:
        return int(self.target.shape[0])

    @property
    def max_objects(self) -> int:
        return int(self.active.shape[1])

    @property
    def slot_types(self) -> tuple[int, ...] | None:
        """Every scene's geom type per slot, when the bank has one slot layout (it has, from
        `slot_layout`), as the static `Scene.slot_types` its tasks carry."""
        return static_slot_types(self.geom_type)

    def scene(self, i: int) -> Scene:
        """Scene i (numpy leaves); the table is the unbounded plane z = 0."""
        return with_slot_types(Scene(
            geom_type=self.geom_type[i], size=self.size[i], pos=self.pos[i], rot=self.rot[i],
            active=self.active[i], table_active=np.asarray(True),
            table_half=np.zeros(2, np.float32)))

    def episodes(self) -> tuple[np.ndarray, np.ndarray]:
        """(scene index, target slot) of every episode: each active slot of a training scene
        (§6.2: 200 scenes x 35 objects), the designated target of an evaluation scene."""
        if self.category == TRAIN:
            return tuple(a.astype(np.int32) for a in np.nonzero(self.active))
        return np.arange(self.num_scenes, dtype=np.int32), self.target.copy()

    def task(self, i: int, target: int | None = None):
        """`envs.search.Task` of scene i with the tag of slot `target` (default: the scene's)."""
        import jax
        import jax.numpy as jnp

        from envs.search import Task
        target = int(self.target[i]) if target is None else int(target)
        if not 0 <= target < self.max_objects or not self.active[i, target]:
            raise ValueError(f"scene {i}: slot {target} is not an active object; "
                             f"active slots: {np.flatnonzero(self.active[i]).tolist()}")
        scene = self.scene(i)
        return Task(scene=jax.tree.map(jnp.asarray, scene),
                    tag=jnp.asarray(self.tag_pos[i, target]),
                    tag_axis=jnp.asarray(self.tag_axis[i, target]),
                    material=jnp.asarray(slot_materials(self.item[i])))

    def tasks(self, indices: Sequence[int] | np.ndarray,
              targets: Sequence[int] | np.ndarray | None = None):
        """A `Task` with a leading batch axis (for vmap) over scenes `indices`, slots `targets`
        (default: each scene's designated target)."""
        import jax.numpy as jnp

        from envs.search import Task
        idx = np.asarray(indices, np.int64)
        tgt = self.target[idx] if targets is None else np.asarray(targets, np.int64)
        if idx.shape != tgt.shape or idx.ndim != 1:
            raise ValueError(f"indices {idx.shape} and targets {tgt.shape} must be equal 1-D")
        if np.any(tgt < 0) or np.any(tgt >= self.max_objects) or not np.all(
                self.active[idx, np.clip(tgt, 0, self.max_objects - 1)]):
            raise ValueError("every target must be an active slot of its scene")
        n = len(idx)
        scene = Scene(geom_type=jnp.asarray(self.geom_type[idx]),
                      size=jnp.asarray(self.size[idx]), pos=jnp.asarray(self.pos[idx]),
                      rot=jnp.asarray(self.rot[idx]), active=jnp.asarray(self.active[idx]),
                      table_active=jnp.ones(n, bool), table_half=jnp.zeros((n, 2), jnp.float32),
                      slot_types=self.slot_types)
        return Task(scene=scene, tag=jnp.asarray(self.tag_pos[idx, tgt]),
                    tag_axis=jnp.asarray(self.tag_axis[idx, tgt]),
                    material=jnp.asarray(slot_materials(self.item[idx])))


def _accept(category: str, drop: Drop, scene: Scene, cfg, rng) -> str:
    """'' if the settled scene fits its category, else why not."""
    if category == TRAIN:
        return "" if scene.active.any() else "no object left on the table"
    t = drop.target
    if not scene.active[t]:
        return "target left the workspace"
    n_dis = int(scene.active.sum()) - 1
    if n_dis < cfg.scenes.min_distractors:
        return f"only {n_dis} distractors left on the table"
    if category.startswith("nlos"):
        seen = target_visibility(scene, t, camera_positions(cfg), rng, cfg)
        return "target visible from above" if seen.any() else ""
    above = np.array([[scene.pos[t][0], scene.pos[t][1], cfg.workspace.reach_upper[2]]],
                     np.float32)
    share = float(target_visibility(scene, t, above, rng, cfg).mean())
    return "" if share >= cfg.scenes.los_visible else f"target {share:.0%} visible from above"


def _posed_scene(model, qpos, drop: Drop, cfg, waves: int = 1) -> Scene:
    """The Scene at `qpos`: used slots of the first `waves` waves inside the workspace active."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    scene = scene_from_mujoco(model, data, max_objects=len(drop.items))
    active = drop.used & (drop.wave < waves) & in_workspace(np.asarray(scene.pos, float), cfg)
    return scene.replace(active=active)


def settle_drops(category: str, drops: Sequence[Drop], models, steps: int, backend: str, cfg,
                 seed: int, indices: Sequence[int], attempts: Sequence[int]):
    """Settles drops wave by wave: all first waves in one batch, then the scenes with a second
    wave (NLOS covers, `cover_target`; a buried target's pile, `drop_onto`) in
    another; final (qpos, qvel) per scene.

    Args:
      category: the bank's scene category (`TRAIN` or one of `EVAL_CATEGORIES`).
      drops: B `Drop`s, the initial conditions (`sample_drop`).
      models: B MuJoCo models, `build_model` of each drop's items.
      steps: physics steps per wave (config scenes.settle_steps).
      backend: 'rollout', 'mjx' or 'auto' (`settle`).
      cfg: the whole config (workspace, scenes).
      seed: the bank's seed, for the second wave's random poses (`drop_rng` stream 3).
      indices: B scene indices within the bank.
      attempts: B drop attempt numbers.

    Returns:
      (qpos, qvel): (B, nq) and (B, nv) float64 final states.
    """
    q, v = settle(models, np.stack([d.qpos.reshape(-1) for d in drops]), steps, backend)
    second = [k for k, d in enumerate(drops) if np.any(d.wave > 0)]
    if second:
        def wave(k):
            scene = _posed_scene(models[k], q[k], drops[k], cfg)
            rng = drop_rng(category, seed, indices[k], attempts[k], 3)
            if category in BURIED_CATEGORIES:
                return drop_onto(drops[k], scene, q[k], rng, cfg).reshape(-1)
            return cover_target(drops[k], scene, q[k], rng).reshape(-1)
        starts = [wave(k) for k in second]
        q2, v2 = settle([models[k] for k in second], np.stack(starts), steps, backend)
        q[second], v[second] = q2, v2
    return q, v


def _finish(category, drop, model, qpos, qvel, cfg, seed, index, attempt):
    """The settled scene's arrays, or (None, reason) to re-drop."""
    m = len(drop.items)
    scene = _posed_scene(model, qpos, drop, cfg, waves=2)
    active = np.asarray(scene.active)
    check = check_settled(model, qpos, qvel, active, cfg)
    if not check.ok:
        return None, "unsettled: " + check.reason
    scene = scene.replace(active=active)
    why = _accept(category, drop, scene, cfg, drop_rng(category, seed, index, attempt, 1))
    if why:
        return None, why
    rng = drop_rng(category, seed, index, attempt, 2)
    tag_pos, tag_axis = np.zeros((m, 3)), np.zeros((m, 3))
    tag_axis[:, 0] = 1.0
    for j in np.flatnonzero(drop.used):
        tag_pos[j], tag_axis[j] = surface_tag(rng, int(scene.geom_type[j]), scene.size[j],
                                              scene.pos[j], scene.rot[j])
    return dict(geom_type=scene.geom_type, size=scene.size, pos=scene.pos, rot=scene.rot,
                active=active, item=np.where(drop.used, drop.items, -1), tag_pos=tag_pos,
                tag_axis=tag_axis, target=drop.target, attempts=attempt), ""


def generate_bank(category: str, count: int, seed: int, cfg, backend: str = "auto",
                  settle_steps: int | None = None, start: int = 0,
                  progress: Callable[[str], None] | None = None) -> Bank:
    """Scenes `start` .. `start + count - 1` of the bank (category, seed), settled and checked.

    Scene i is a function of (category, seed, i, cfg, settle_steps, backend) alone: it is drop
    attempt a = 0, 1, ... (`sample_drop`) until one settles (`check_settled`) and fits the
    category (`_accept`), so any scene can be regenerated on its own. Raises RuntimeError when a
    scene needs more than `scenes.max_attempts` drops.

    Args:
      category: `TRAIN` (§6.2), one of the five `CATEGORIES` (§7, Fig. 7; NLOS targets under
        flat covers) or one of the `BURIED_CATEGORIES` (NLOS targets buried by the drop).
      count: scenes to generate, >= 1.
      seed: the bank's seed.
      cfg: the whole config (workspace, camera, scenes; their hash goes in the header).
      backend: 'rollout', 'mjx' or 'auto' (`default_backend()`).
      settle_steps: physics steps per settling wave; None: config scenes.settle_steps.
      start: index of the first scene.
      progress: called with a one-line progress message after every settling batch.

    Returns:
      A `Bank` of `count` scenes (arrays (count, M, ...), M = `num_slots(category, cfg)`).
    """
    category_code(category)
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    steps = cfg.scenes.settle_steps if settle_steps is None else int(settle_steps)
    if steps < 1:
        raise ValueError(f"settle_steps must be at least 1, got {steps}")
    backend = default_backend() if backend == "auto" else backend
    cfg = dataclasses.replace(cfg, scenes=dataclasses.replace(cfg.scenes, settle_steps=steps))
    attempts = np.zeros(count, int)
    results: dict[int, dict] = {}
    reasons: dict[str, int] = {}
    pending = list(range(count))
    while pending:
        drops = [sample_drop(category, seed, start + i, attempts[i], cfg) for i in pending]
        models = [build_model(d.items, cfg) for d in drops]
        qpos, qvel = settle_drops(category, drops, models, steps, backend, cfg, seed,
                                  [start + i for i in pending], [attempts[i] for i in pending])
        retry = []
        for i, d, m, q, v in zip(pending, drops, models, qpos, qvel):
            res, why = _finish(category, d, m, q, v, cfg, seed, start + i, attempts[i])
            if res is not None:
                results[i] = res
                continue
            reasons[why.split(" ")[0]] = reasons.get(why.split(" ")[0], 0) + 1
            attempts[i] += 1
            if attempts[i] >= cfg.scenes.max_attempts:
                raise RuntimeError(f"{category} scene {start + i} (seed {seed}): no acceptable "
                                   f"drop in {attempts[i]} attempts; last: {why}")
            retry.append(i)
        if progress is not None:
            progress(f"{len(results)}/{count} scenes accepted, {len(retry)} to re-drop "
                     f"({', '.join(f'{k} {n}' for k, n in sorted(reasons.items())) or 'none'})")
        pending = retry
    header = {"format": BANK_FORMAT, "format_version": BANK_FORMAT_VERSION,
              "generator_version": generator_version(category), "category": category,
              "seed": int(seed),
              "start": int(start), "count": int(count), "max_objects": num_slots(category, cfg),
              "settle_steps": steps, "backend": backend, "config_hash": bank_config_hash(cfg),
              "library": [it.name for it in LIBRARY]}
    arrays = {k: np.stack([np.asarray(results[i][k]) for i in range(count)]).astype(dt)
              for k, (dt, _) in BANK_ARRAYS.items()}
    return Bank(header=header, **arrays)


def save_bank(bank: Bank, path: str | Path) -> Path:
    """Writes the bank as a compressed `.npz` (JSON header as uint8, with `sha256` over the
    header and every array) atomically; returns path."""
    arrays = {k: np.asarray(getattr(bank, k)).astype(dt) for k, (dt, _) in BANK_ARRAYS.items()}
    header = with_checksum({**bank.header, "format_version": BANK_FORMAT_VERSION}, arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(),
                                                  np.uint8), **arrays)
    return write_atomic(path, buf.getvalue())


def load_bank(path: str | Path, expect_category: str | None = None, cfg=None) -> Bank:
    """Loads a bank written by `save_bank`, without pickle, checking every field.

    Raises BankError naming the field for: an unreadable, truncated or corrupt file, a missing
    or malformed header or array, a wrong dtype or shape, another format version, a generator
    version its category does not accept (`loadable_versions`), a category other than
    `expect_category`, (when `cfg` is given) another config hash, or
    content that does not match the header's `sha256` (format version 2; version 1 banks,
    written before checksums, are read without one). The returned header has no `sha256`.
    """
    path = Path(path)
    try:
        raw = read_npz(path)
    except FileNotFoundError:
        raise BankError(path, "<file>", "no such file") from None
    except ValueError as e:
        raise BankError(path, "<file>", str(e)) from None
    if "header" not in raw:
        raise BankError(path, "header", "missing")
    h = raw["header"]
    if h.dtype != np.uint8 or h.ndim != 1:
        raise BankError(path, "header", f"expected 1-D uint8 JSON, got {h.dtype} {h.shape}")
    try:
        header = json.loads(h.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BankError(path, "header", f"not JSON ({e})") from None
    if not isinstance(header, dict):
        raise BankError(path, "header", "must be a JSON object")
    for key, typ in _HEADER.items():
        if key not in header:
            raise BankError(path, f"header.{key}", "missing")
        if not isinstance(header[key], typ) or isinstance(header[key], bool):
            raise BankError(path, f"header.{key}", f"expected {typ.__name__}, "
                                                   f"got {header[key]!r}")
    if header["format"] != BANK_FORMAT:
        raise BankError(path, "header.format", f"expected {BANK_FORMAT!r}, got "
                                               f"{header['format']!r}")
    if header["format_version"] not in (BANK_FORMAT_VERSION, *BANK_LEGACY_VERSIONS):
        raise BankError(path, "header.format_version", f"expected {BANK_FORMAT_VERSION}, got "
                        f"{header['format_version']} (regenerate the bank: see data/README.md)")
    if header["library"] != [it.name for it in LIBRARY]:
        raise BankError(path, "header.library", "the object library differs from this code's")
    category = header["category"]
    if category != TRAIN and category not in EVAL_CATEGORIES:
        raise BankError(path, "header.category", f"unknown category {category!r}")
    if header["generator_version"] not in loadable_versions(category):
        raise BankError(path, "header.generator_version", f"expected one of "
                        f"{list(loadable_versions(category))} for {category!r}, got "
                        f"{header['generator_version']} (regenerate the bank: see "
                        f"data/README.md)")
    if expect_category is not None and category != expect_category:
        raise BankError(path, "header.category", f"expected {expect_category!r}, "
                                                 f"got {category!r}")
    if cfg is not None and header["config_hash"] != bank_config_hash(cfg):
        raise BankError(path, "header.config_hash", f"bank made with config "
                        f"{header['config_hash']}, this config is {bank_config_hash(cfg)}")
    dims = {"N": header["count"], "M": header["max_objects"]}
    arrays = {}
    for key, (dt, shape) in BANK_ARRAYS.items():
        if key not in raw:
            raise BankError(path, key, "missing")
        a = raw[key]
        want = tuple(dims.get(s, s) for s in shape)
        if a.dtype != dt:
            raise BankError(path, key, f"expected dtype {np.dtype(dt)}, got {a.dtype}")
        if a.shape != want:
            raise BankError(path, key, f"expected shape {want}, got {a.shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise BankError(path, key, "holds non-finite values")
        arrays[key] = a
    t = arrays["target"]
    if category == TRAIN and np.any(t != -1):
        raise BankError(path, "target", "a training bank's targets must all be -1")
    if category != TRAIN:
        if np.any((t < 0) | (t >= dims["M"])):
            raise BankError(path, "target", f"slots must lie in [0, {dims['M']})")
        if not np.all(arrays["active"][np.arange(dims["N"]), t]):
            raise BankError(path, "target", "every target must be an active slot")
    if header["format_version"] == BANK_FORMAT_VERSION or CHECKSUM_FIELD in header:
        why = checksum_problem(header, arrays)
        if why:
            raise BankError(path, f"header.{CHECKSUM_FIELD}", why)
    return Bank(header={k: v for k, v in header.items() if k != CHECKSUM_FIELD}, **arrays)
