"""Scenes (DESIGN §3): the object library, piles settled by physics, categories and banks.

`scene_from_mujoco` turns any MuJoCo model made of primitives into fixed `Scene` slots. On top of
it:

* `LIBRARY`: 15 everyday items, each ONE MuJoCo geom (sphere, capsule or box), so that slot j of
  a scene is body j of its model and physics and the depth camera see the same shape. MJX 3.17
  has no cylinder-box or ellipsoid-box collision, so round items are capsules (bottles, cans,
  tape rolls, tools) or spheres (balls, a plush toy); there are no cylinders or ellipsoids.
* `sample_drop`: the initial conditions of one scene, deterministic from (category, seed, scene
  index, attempt): objects at random poses around 0-3 pile centres (§6.2), stacked from the table
  up by bounding spheres so that nothing starts interpenetrating.
* `settle`: one function, two backends on the same MJCF models: MuJoCo's C `mujoco.rollout`
  (default on CPU, DESIGN §5) and MJX (`mjx.step` under `lax.scan`, `vmap` over scenes; default
  on an accelerator).
* `check_settled`: settling is checked, not assumed (speeds and penetration, in MuJoCo's C engine
  for both backends); a failed scene is re-dropped with the next attempt number.
* Categories: `train` (§6.2: 0-3 piles of 35 objects, any object may be the target) and the five
  of Fig. 7 (§7: 5-15 distractors; in NLOS the target is hidden from every camera pose above,
  checked by ray casting with `rfusion_jax.camera.ray_scene`).
* Banks: `generate_bank`, `save_bank`, `load_bank` (versioned `.npz`, JSON header, no pickle),
  and `Bank.task` / `Bank.tasks` give `envs.search.Task`s.

Fixed slot layout. Every scene of a bank has the same number of slots with the same geom type in
each slot (`slot_layout`: the library's type mix, interleaved); a scene chooses which item of that
type fills a slot, and which slots are used. Unused slots are parked at rest on the table far
outside the workspace and are inactive in the Scene. So all models of a bank share one structure:
`mujoco.rollout` takes them as a list, and MJX stacks their (numeric) model arrays and vmaps over
models and states alike, which is what lets the two backends run the very same scenes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import numpy as np

from rfusion_jax.files import (
    CHECKSUM_FIELD,
    checksum_problem,
    read_npz,
    with_checksum,
    write_atomic,
)
from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_CYLINDER,
    GEOM_ELLIPSOID,
    GEOM_PLANE,
    GEOM_SPHERE,
    Scene,
    static_slot_types,
    with_slot_types,
)

SUPPORTED_GEOMS = (GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX)
_TABLE_TOL = 1e-9  # a plane is the table when it lies at z = 0 with normal +z to this tolerance


def _geom_label(model: mujoco.MjModel, i: int) -> str:
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i)
    type_name = mujoco.mjtGeom(int(model.geom_type[i])).name
    return f"geom {i}{f' ({name!r})' if name else ''} of type {type_name}"


def _is_table(pos: np.ndarray, mat: np.ndarray) -> bool:
    return abs(pos[2]) < _TABLE_TOL and np.allclose(mat[:, 2], (0.0, 0.0, 1.0), atol=_TABLE_TOL)


def scene_from_mujoco(model: mujoco.MjModel, data: mujoco.MjData,
                      max_objects: int | None = None) -> Scene:
    """The model's geoms at the poses in `data` (run mj_forward/mj_kinematics first) as a Scene.

    A plane at z = 0 facing +z becomes the scene's table (its half-extents kept, MuJoCo's size 0
    meaning unbounded; one table at most); every other primitive, other planes included, fills
    a slot in geom order. Slots beyond those used are inactive. Geoms MuJoCo's ray caster would
    skip (alpha 0, group filters) are still converted: pass a model without them.

    Raises:
      ValueError: for a mesh, height field, SDF or other non-primitive geom (naming it), or when
        more slots are needed than `max_objects` (default: exactly as many as needed, min 1).
    """
    slots, table_half, has_table = [], np.zeros(2), False
    for i in range(model.ngeom):
        gtype = int(model.geom_type[i])
        if gtype not in SUPPORTED_GEOMS:
            raise ValueError(f"{_geom_label(model, i)} is not supported: the camera ray-casts "
                             f"only planes, spheres, capsules, ellipsoids, cylinders and boxes")
        pos, mat = np.asarray(data.geom_xpos[i]), np.asarray(data.geom_xmat[i]).reshape(3, 3)
        if gtype == GEOM_PLANE and not has_table and _is_table(pos, mat):
            has_table, table_half = True, np.asarray(model.geom_size[i][:2])
            continue
        slots.append((gtype, np.asarray(model.geom_size[i]), pos, mat))
    n = max(len(slots), 1) if max_objects is None else max_objects
    if len(slots) > n:
        raise ValueError(f"the model has {len(slots)} non-table geoms but max_objects={n}; "
                         f"raise max_objects")
    geom_type = np.full(n, GEOM_SPHERE, np.int32)
    size = np.ones((n, 3), np.float32)      # harmless values for inactive slots
    pos = np.zeros((n, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
    active = np.zeros(n, bool)
    for j, (gtype, s, p, m) in enumerate(slots):
        geom_type[j], size[j], pos[j], rot[j], active[j] = gtype, s, p, m, True
    return with_slot_types(Scene(geom_type=geom_type, size=size, pos=pos, rot=rot, active=active,
                                 table_active=np.asarray(has_table),
                                 table_half=table_half.astype(np.float32)))


# --- The object library ------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Item:
    """One everyday item as a single MuJoCo primitive (size is MuJoCo's geom size)."""

    name: str
    geom_type: int                 # GEOM_SPHERE, GEOM_CAPSULE or GEOM_BOX
    size: tuple[float, ...]        # sphere (r,), capsule (r, half-length), box half-extents (m)
    mass: float                    # kg
    friction: float                # sliding friction coefficient

    @property
    def extents(self) -> np.ndarray:
        """Full extents (3,) in metres along the geom's own axes."""
        s = self.size
        if self.geom_type == GEOM_SPHERE:
            return np.full(3, 2 * s[0])
        if self.geom_type == GEOM_CAPSULE:
            return np.array([2 * s[0], 2 * s[0], 2 * (s[0] + s[1])])
        return 2 * np.asarray(s, float)

    @property
    def rbound(self) -> float:
        """Radius of the bounding sphere about the geom centre (MuJoCo's geom_rbound)."""
        s = self.size
        if self.geom_type == GEOM_SPHERE:
            return s[0]
        if self.geom_type == GEOM_CAPSULE:
            return s[0] + s[1]
        return float(np.linalg.norm(s))


LIBRARY: tuple[Item, ...] = (
    Item("chalk_box", GEOM_BOX, (0.045, 0.03, 0.02), 0.12, 0.6),       # 9 x 6 x 4 cm
    Item("water_bottle", GEOM_CAPSULE, (0.035, 0.075), 0.50, 0.5),      # 7 cm across, 22 cm long
    Item("tissue_box", GEOM_BOX, (0.12, 0.06, 0.05), 0.25, 0.5),        # 24 x 12 x 10 cm
    Item("tennis_ball", GEOM_SPHERE, (0.033,), 0.058, 0.8),             # 6.6 cm
    Item("soda_can", GEOM_CAPSULE, (0.033, 0.028), 0.37, 0.4),          # 6.6 x 12.2 cm
    Item("toy_block", GEOM_BOX, (0.02, 0.02, 0.02), 0.03, 0.7),         # 4 cm cube
    Item("tape_roll", GEOM_CAPSULE, (0.03, 0.012), 0.12, 0.6),          # 6 x 8.4 cm roll
    Item("work_glove", GEOM_BOX, (0.10, 0.05, 0.015), 0.08, 0.9),       # 20 x 10 x 3 cm, flat
    Item("toy_ball", GEOM_SPHERE, (0.06,), 0.10, 0.8),                  # 12 cm
    Item("paperback", GEOM_BOX, (0.10, 0.07, 0.015), 0.35, 0.5),        # 20 x 14 x 3 cm
    Item("screwdriver", GEOM_CAPSULE, (0.015, 0.075), 0.10, 0.5),       # 3 x 18 cm
    Item("sponge", GEOM_BOX, (0.05, 0.035, 0.02), 0.02, 1.0),           # 10 x 7 x 4 cm
    Item("marker", GEOM_CAPSULE, (0.015, 0.05), 0.03, 0.5),             # 3 x 13 cm
    Item("plush_toy", GEOM_SPHERE, (0.045,), 0.06, 0.9),                # 9 cm
    Item("wrench", GEOM_BOX, (0.09, 0.018, 0.015), 0.20, 0.4),          # 18 x 3.6 x 3 cm
)

GENERATOR_VERSION = 1   # bump whenever the library, sampling or settling changes a bank's bytes
BANK_FORMAT = "rfusion-scene-bank"
BANK_FORMAT_VERSION = 2  # 2: the header carries `sha256` over the header and every array
BANK_LEGACY_VERSIONS = (1,)  # read without a checksum: banks written before checksums existed
TRAIN = "train"
CATEGORIES = ("los_scattered", "los_one_pile", "nlos_one_pile", "nlos_two_piles",
              "nlos_big_small_pile")
NLOS_TARGET_MAX = 0.10   # NLOS targets: items at most this long (m), not balls (they roll out)
NLOS_COVERS = 2          # NLOS: flat boxes laid over the target (§7: hidden by a larger item),
NLOS_COVER_WIDTH = 0.10  # each at least this wide (m) in its narrower direction
NLOS_MIN_DISTRACTORS = 10  # NLOS piles hold 10-15 items (§9.5: "similar number of items")
_GAP = 0.003             # vertical clearance between bounding spheres at the drop (m)
_CANDIDATES = 6          # x-y draws per object; the lowest resting drop height wins (compact piles)
_PARK = (3.0, 3.0)       # unused slots rest on the table from here on, far outside the workspace
_ROLL_CHUNK = 100        # rollout steps per call (rollout returns every step's state)
_SQ = np.sqrt(0.5)
_LYING = np.array([_SQ, 0.0, _SQ, 0.0])   # capsule axis z turned onto x: lying on its side


def slot_layout(max_objects: int) -> np.ndarray:
    """(max_objects,) int32 geom type of each slot: the library's types, interleaved, repeated."""
    order = np.array([it.geom_type for it in LIBRARY], np.int32)
    return order[np.arange(max_objects) % len(LIBRARY)]


def _items_of(geom_type: int, ok: Callable[[Item], bool] = lambda it: True) -> list[int]:
    return [k for k, it in enumerate(LIBRARY) if it.geom_type == geom_type and ok(it)]


# --- Drops: initial conditions -----------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Drop:
    """Initial conditions of one scene (numpy)."""

    items: np.ndarray   # (M,) int32 library index of each slot
    used: np.ndarray    # (M,) bool: dropped (False: parked outside the workspace)
    qpos: np.ndarray    # (M, 7) free-joint position and quaternion (w, x, y, z)
    target: int         # designated target slot, -1 for training scenes (any may be)
    piles: np.ndarray   # (P, 2) pile centres (x, y), P = 0 for scattered scenes
    wave: np.ndarray    # (M,) int32: 0 dropped at once; 1 placed after the first settling


def _category_code(category: str) -> int:
    if category == TRAIN:
        return 0
    if category not in CATEGORIES:
        raise ValueError(f"unknown scene category {category!r}; known: {[TRAIN, *CATEGORIES]}")
    return 1 + CATEGORIES.index(category)


def _rng(category: str, seed: int, index: int, attempt: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(index), int(attempt), _category_code(category),
                                  stream])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _yaw_quat(a: float) -> np.ndarray:
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


def _rest_pose(item: Item, yaw: float) -> tuple[float, np.ndarray]:
    """Centre height and quaternion of the item lying flat on the table."""
    if item.geom_type == GEOM_CAPSULE:
        return item.size[0], _quat_mul(_yaw_quat(yaw), _LYING)
    if item.geom_type == GEOM_BOX:
        return item.size[2], _yaw_quat(yaw)
    return item.size[0], _yaw_quat(yaw)


class _Placer:
    """Stacks bounding spheres from the table up: each object drops onto what is below it."""

    def __init__(self, rng: np.random.Generator, lower, upper):
        self.rng, self.lower, self.upper = rng, np.asarray(lower[:2]), np.asarray(upper[:2])
        self.xyz, self.r, self.tops = [], [], []

    def height(self, xy: np.ndarray, r: float) -> float:
        z = r + _GAP
        for p, rj in zip(self.xyz, self.r):
            dh2 = float(np.sum((p[:2] - xy) ** 2))
            reach = (r + rj) ** 2
            if dh2 < reach:
                z = max(z, p[2] + np.sqrt(reach - dh2) + _GAP)
        return z

    def place(self, r: float, centre: np.ndarray | None, spread: float,
              candidates: int = _CANDIDATES) -> np.ndarray:
        """Lowest of a few drop points near `centre` (N(centre, spread), or uniform if None)."""
        lo, hi = self.lower + min(r, 0.05), self.upper - min(r, 0.05)
        best = None
        for _ in range(candidates):
            if centre is None:
                xy = self.rng.uniform(lo, hi)
            else:
                xy = np.clip(centre + spread * self.rng.standard_normal(2), lo, hi)
            z = self.height(xy, r)
            if best is None or z < best[2]:
                best = np.array([xy[0], xy[1], z])
        self.add(best, r)
        return best

    def add(self, xyz: np.ndarray, r: float, top: float | None = None) -> None:
        self.xyz.append(np.asarray(xyz, float))
        self.r.append(float(r))
        self.tops.append(xyz[2] + r if top is None else float(top))

    def top(self, xy: np.ndarray, half: float) -> float:
        """Highest top among placed objects whose bounding circle meets a disc of radius
        `half` at `xy` (0: the table)."""
        return max([t for p, r, t in zip(self.xyz, self.r, self.tops)
                    if np.hypot(*(p[:2] - xy)) < half + r], default=0.0)


def _pile_centres(rng, n: int, cfg) -> np.ndarray:
    lo = np.asarray(cfg.workspace.lower[:2]) + cfg.scenes.pile_margin
    hi = np.asarray(cfg.workspace.upper[:2]) - cfg.scenes.pile_margin
    hi = np.maximum(hi, lo)
    centres = []
    for _ in range(n):
        for _try in range(100):  # keep piles apart when the table allows
            c = rng.uniform(lo, hi)
            if all(np.linalg.norm(c - d) > 0.3 for d in centres):
                break
        centres.append(c)
    return np.asarray(centres, float).reshape(n, 2)


def _spread(cfg, n: int) -> float:
    return cfg.scenes.pile_spread * np.sqrt(max(n, 5) / 5.0)


def _random_quat(rng) -> np.ndarray:
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)


def _num_slots(category: str, cfg) -> int:
    return cfg.scenes.train_objects if category == TRAIN else cfg.scenes.eval_slots


def sample_drop(category: str, seed: int, index: int, attempt: int, cfg) -> Drop:
    """Initial conditions of scene `index` of a bank, try number `attempt` (deterministic).

    Training (§6.2): 0 to `max_piles` piles (0: scattered over the table), every object assigned
    to a random pile and dropped from a random pose about its centre. Evaluation (§7, Fig. 7):
    5-15 distractors plus a target; LOS categories drop the target last (scattered, or on top of
    the pile), NLOS ones lay a small target (<= NLOS_TARGET_MAX long) flat at a pile's centre and
    drop two larger items straight onto it before the rest of the pile.
    """
    sc = cfg.scenes
    rng = _rng(category, seed, index, attempt, 0)
    m = _num_slots(category, cfg)
    layout = slot_layout(m)
    items = np.array([_items_of(t)[0] for t in layout], np.int32)   # parked slots' items
    used = np.zeros(m, bool)
    wave = np.zeros(m, np.int32)
    qpos = np.zeros((m, 7))
    placer = _Placer(rng, cfg.workspace.lower, cfg.workspace.upper)

    def drop(slot, item, centre, spread, candidates=_CANDIDATES):
        items[slot], used[slot] = item, True
        qpos[slot, :3] = placer.place(LIBRARY[item].rbound, centre, spread, candidates)
        qpos[slot, 3:] = _random_quat(rng)

    def pick_item(slot, ok=lambda it: True):
        choices = _items_of(int(layout[slot]), ok)
        return int(choices[rng.integers(len(choices))]) if choices else None

    target = -1
    if category == TRAIN:
        n_piles = int(rng.integers(sc.max_piles + 1))
        centres = _pile_centres(rng, n_piles, cfg)
        pile_of = rng.integers(max(n_piles, 1), size=m)
        for slot in rng.permutation(m):
            n_in = int(np.sum(pile_of == pile_of[slot]))
            drop(slot, pick_item(slot), centres[pile_of[slot]] if n_piles else None,
                 _spread(cfg, n_in))
    else:
        nlos = category.startswith("nlos")
        lo_dis = max(sc.min_distractors, min(NLOS_MIN_DISTRACTORS, sc.max_distractors)) \
            if nlos else sc.min_distractors
        n_dis = int(rng.integers(lo_dis, sc.max_distractors + 1))
        small = (lambda it: it.extents.max() <= NLOS_TARGET_MAX
                 and it.geom_type != GEOM_SPHERE) if nlos else (lambda it: True)
        slots = [int(s) for s in rng.permutation(m)]
        target = next(s for s in slots if _items_of(int(layout[s]), small))
        t_item = pick_item(target, small)
        others = [s for s in slots if s != target][:n_dis]
        n_piles = {"los_scattered": 0, "los_one_pile": 1, "nlos_one_pile": 1,
                   "nlos_two_piles": 2, "nlos_big_small_pile": 2}[category]
        centres = _pile_centres(rng, n_piles, cfg)
        if category == "nlos_two_piles":
            n_first = (n_dis + 1) // 2
        elif category == "nlos_big_small_pile":
            n_first = max(n_dis - max(2, n_dis // 4), 2)
        else:
            n_first = n_dis
        first, second = others[:n_first], others[n_first:]
        covers = []
        if nlos:  # the target flat at the centre, the pile around it, larger items flat on top
            t = LIBRARY[t_item]
            xy = centres[0] + 0.01 * rng.standard_normal(2)
            z, q = _rest_pose(t, rng.uniform(0, 2 * np.pi))
            items[target], used[target] = t_item, True
            qpos[target] = np.concatenate([[xy[0], xy[1], z + _GAP], q])
            placer.add(qpos[target, :3], t.rbound)
            longer = lambda it: (it.geom_type == GEOM_BOX
                                 and np.sort(it.extents)[1] >= NLOS_COVER_WIDTH)
            covers = [s for s in first if _items_of(int(layout[s]), longer)][:NLOS_COVERS]
        for s in [s for s in first if s not in covers]:
            drop(s, pick_item(s), centres[0] if n_piles else None, _spread(cfg, n_first))
        for c in covers:  # the second wave: laid flat over the settled target (`_cover`)
            items[c], used[c], wave[c] = pick_item(c, longer), True, 1
        for s in second:
            drop(s, pick_item(s), centres[1], _spread(cfg, len(second)))
        if not nlos:  # LOS: the target comes last, scattered or onto the pile
            drop(target, t_item, centres[0] if n_piles else None, _spread(cfg, n_dis))
    for j in np.flatnonzero(~used | (wave > 0)):  # parked at rest, far away
        z, q = _rest_pose(LIBRARY[items[j]], 0.0)
        qpos[j] = np.concatenate([[_PARK[0] + 0.6 * j, _PARK[1], z], q])
    return Drop(items=items, used=used, qpos=qpos, target=int(target), piles=centres, wave=wave)


def _top(geom_type: int, size: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> float:
    """Highest z of a posed primitive."""
    if geom_type == GEOM_BOX:
        return float(pos[2] + np.abs(rot[2]) @ size)
    if geom_type == GEOM_CAPSULE:
        return float(pos[2] + size[0] + size[1] * abs(rot[2, 2]))
    return float(pos[2] + size[0])


def _cover(drop: Drop, scene: Scene, qpos: np.ndarray, rng) -> np.ndarray:
    """(M, 7) poses of the second wave: each cover flat above the settled target, just clear of
    the tallest object under its footprint, turned a random yaw (NLOS, §7)."""
    qpos = np.array(qpos, float).reshape(-1, 7)
    t = drop.target
    for c in np.flatnonzero(drop.wave == 1):
        it = LIBRARY[int(drop.items[c])]
        xy = np.asarray(scene.pos[t][:2], float) + 0.01 * rng.standard_normal(2)
        half = it.extents.max() / 2
        under = [j for j in np.flatnonzero(scene.active)
                 if np.hypot(*(scene.pos[j][:2] - xy)) < half + LIBRARY[drop.items[j]].rbound]
        floor = max([_top(int(scene.geom_type[j]), np.asarray(scene.size[j], float),
                          np.asarray(scene.pos[j], float), np.asarray(scene.rot[j], float))
                     for j in under], default=0.0)
        z, q = _rest_pose(it, rng.uniform(0, 2 * np.pi))
        qpos[c] = np.concatenate([[xy[0], xy[1], floor + z + _GAP], q])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, q)
        scene = scene.replace(
            pos=np.asarray(scene.pos).copy(), active=np.asarray(scene.active).copy())
        scene.pos[c], scene.active[c] = qpos[c, :3], True
        scene = scene.replace(rot=np.asarray(scene.rot).copy())
        scene.rot[c] = rot.reshape(3, 3)
    return qpos


# --- Physics -----------------------------------------------------------------------------------

def model_xml(items: Sequence[int], cfg) -> str:
    """MJCF of a scene: the table plane z = 0 (unbounded) and one free body per slot."""
    sc = cfg.scenes
    lines = [
        '<mujoco model="rfusion_pile">',
        f'  <option timestep="{sc.timestep!r}" iterations="{sc.solver_iterations}" '
        f'ls_iterations="{sc.ls_iterations}" solver="Newton"/>',
        # MJX sizes its contact buffers from these (DESIGN §5); MuJoCo's C engine ignores them.
        '  <custom><numeric name="max_contact_points" data="128"/>'
        '<numeric name="max_geom_pairs" data="256"/></custom>',
        '  <worldbody>',
        '    <geom name="table" type="plane" size="0 0 0.05" friction="0.6 0.005 0.0001"/>',
    ]
    names = {GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_BOX: "box"}
    for j, k in enumerate(items):
        it = LIBRARY[int(k)]
        size = " ".join(repr(float(s)) for s in it.size)
        lines.append(f'    <body name="slot{j}"><freejoint/><geom name="geom{j}" '
                     f'type="{names[it.geom_type]}" size="{size}" mass="{it.mass!r}" '
                     f'friction="{it.friction!r} 0.005 0.0001"/></body>')
    lines += ['  </worldbody>', '</mujoco>']
    return "\n".join(lines)


def build_model(items: Sequence[int], cfg) -> mujoco.MjModel:
    """The compiled scene model, with `angular_damping` on each free joint's rotational dofs."""
    model = mujoco.MjModel.from_xml_string(model_xml(items, cfg))
    damping = np.zeros((len(items), 6))
    damping[:, 3:] = cfg.scenes.angular_damping
    model.dof_damping[:] = damping.reshape(-1)
    return model


def default_backend() -> str:
    """'mjx' on an accelerator, 'rollout' (MuJoCo's C engine) on CPU (DESIGN §5)."""
    import jax
    return "rollout" if jax.default_backend() == "cpu" else "mjx"


def _settle_rollout(models, qpos, steps):
    from mujoco import rollout
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(models[0])
    states = []
    for m, q in zip(models, qpos):
        mujoco.mj_resetData(m, data)
        data.qpos[:] = q
        s = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, data, s, spec)
        states.append(s)
    state = np.asarray(states)
    threads = [mujoco.MjData(models[0]) for _ in range(max(1, min(os.cpu_count() or 1,
                                                                   len(models))))]
    done = 0
    while done < steps:
        n = min(_ROLL_CHUNK, steps - done)
        state = rollout.rollout(list(models), threads, state, nstep=n)[0][:, -1]
        done += n
    out_q, out_v = [], []
    for m, s in zip(models, state):
        mujoco.mj_setState(m, data, s, spec)
        out_q.append(data.qpos.copy())
        out_v.append(data.qvel.copy())
    return np.asarray(out_q), np.asarray(out_v)


def _settle_mjx(models, qpos, steps, batch: int = 1024):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    def put(m):  # geom_rbound_hfield is static but serves height fields only: share it
        mm = mjx.put_model(m)
        return mm.replace(_impl=mm._impl.replace(geom_rbound_hfield=hfield_rbound))

    hfield_rbound = mjx.put_model(models[0])._impl.geom_rbound_hfield
    first = put(models[0])
    _, treedef = jax.tree_util.tree_flatten(first)
    d0 = mjx.make_data(first)

    @jax.jit
    def run(stacked, q):
        def one(m, q):
            d = d0.replace(qpos=q)
            d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=steps)
            return d.qpos, d.qvel
        return jax.vmap(one)(stacked, q)

    out_q, out_v = [], []
    for start in range(0, len(models), batch):
        chunk = models[start:start + batch]
        leaves = []
        for m in chunk:
            lv, td = jax.tree_util.tree_flatten(put(m))
            if td != treedef:
                raise ValueError("MJX settles a batch in one program: every scene model must "
                                 "share the slot layout (see slot_layout)")
            leaves.append(lv)
        stacked = treedef.unflatten([jnp.stack(ls) for ls in zip(*leaves)])
        q, v = run(stacked, jnp.asarray(qpos[start:start + batch], jnp.float32))
        out_q.append(np.asarray(q, np.float64))
        out_v.append(np.asarray(v, np.float64))
    return np.concatenate(out_q), np.concatenate(out_v)


def settle(models: Sequence[mujoco.MjModel], qpos: np.ndarray, steps: int,
           backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Steps every scene from rest at `qpos` (B, nq) for `steps` steps; final (qpos, qvel).

    backend: 'rollout' (MuJoCo's C `mujoco.rollout`, threaded over scenes), 'mjx' (`mjx.step`
    under `lax.scan`, `vmap` over scenes, batches of 1024) or 'auto' (`default_backend()`).
    Models must share one structure (a bank's slot layout); they may differ in sizes, masses,
    friction.
    """
    backend = default_backend() if backend == "auto" else backend
    qpos = np.asarray(qpos, np.float64)
    if len(models) != len(qpos):
        raise ValueError(f"{len(models)} models but {len(qpos)} initial states")
    if backend == "rollout":
        return _settle_rollout(models, qpos, steps)
    if backend == "mjx":
        return _settle_mjx(models, qpos, steps)
    raise ValueError(f"unknown settling backend {backend!r}; use 'auto', 'rollout' or 'mjx'")


@dataclasses.dataclass(frozen=True)
class SettleCheck:
    """Settling verdict of one scene (MuJoCo's C engine, whatever backend settled it)."""

    ok: bool
    max_speed: float        # m/s over checked slots
    max_spin: float         # rad/s
    max_penetration: float  # m, >= 0, over contacts touching a checked slot
    reason: str             # '' when ok


def check_settled(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, slots: np.ndarray,
                  cfg) -> SettleCheck:
    """Speeds below `max_speed`/`max_spin` and penetration below `max_penetration` on `slots`.

    `slots` (M,) bool marks the slots checked (the used ones that ended in the workspace).
    Contacts are recomputed by `mj_forward` at the final state; a contact's `dist` < 0 is
    penetration.
    """
    sc = cfg.scenes
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)
    v = np.asarray(qvel).reshape(-1, 6)
    speed = np.linalg.norm(v[:, :3], axis=1)[slots]
    spin = np.linalg.norm(v[:, 3:], axis=1)[slots]
    checked_geom = np.concatenate([[False], slots])  # geom 0 is the table
    pen = 0.0
    for c in data.contact[:data.ncon] if data.ncon else []:
        if checked_geom[c.geom1] or checked_geom[c.geom2]:
            pen = max(pen, -float(c.dist))
    max_speed = float(speed.max(initial=0.0))
    max_spin = float(spin.max(initial=0.0))
    reason = ""
    if not np.all(np.isfinite(qpos)) or not np.all(np.isfinite(qvel)):
        reason = "non-finite state"
    elif max_speed > sc.max_speed:
        reason = f"speed {max_speed:.3f} m/s > {sc.max_speed}"
    elif max_spin > sc.max_spin:
        reason = f"spin {max_spin:.3f} rad/s > {sc.max_spin}"
    elif pen > sc.max_penetration:
        reason = f"penetration {1000 * pen:.1f} mm > {1000 * sc.max_penetration:.1f} mm"
    return SettleCheck(not reason, max_speed, max_spin, pen, reason)


def in_workspace(pos: np.ndarray, cfg) -> np.ndarray:
    """(M,) bool: centre inside the workspace's x-y box and not below z = -0.01."""
    lo, hi = np.asarray(cfg.workspace.lower), np.asarray(cfg.workspace.upper)
    xy = pos[:, :2]
    return np.all((xy >= lo[:2]) & (xy <= hi[:2]), axis=1) & (pos[:, 2] >= -0.01)


# --- Visibility (NLOS / LOS) ---------------------------------------------------------------------

def camera_positions(cfg) -> np.ndarray:
    """(2 G², 3) camera positions: a G x G grid over the reach box's bottom and top faces."""
    lo, hi, g = cfg.workspace.reach_lower, cfg.workspace.reach_upper, cfg.scenes.camera_grid
    xs, ys = np.linspace(lo[0], hi[0], g), np.linspace(lo[1], hi[1], g)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.concatenate([np.column_stack([grid, np.full(len(grid), z)])
                           for z in (lo[2], hi[2])]).astype(np.float32)


def view_cone_cos(cfg) -> float:
    """cos of the widest angle off straight down that a top-down camera sees at some yaw."""
    tx = np.tan(np.radians(cfg.camera.hfov_deg) / 2)
    ty = np.tan(np.radians(cfg.camera.vfov_deg) / 2)
    return float(np.cos(np.arctan(np.hypot(tx, ty))))


def _interior_points(rng, geom_type: int, size: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) points inside the primitive (its own frame), shrunk by 10% towards the centre."""
    if geom_type == GEOM_BOX:
        return 0.9 * rng.uniform(-1, 1, (n, 3)) * size
    if geom_type == GEOM_SPHERE:
        d = rng.standard_normal((n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return 0.9 * size[0] * d * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    r, h = size[0], size[1]
    out = []
    while len(out) < n:  # capsule: rejection from its bounding box
        p = rng.uniform(-1, 1, 3) * np.array([r, r, h + r])
        if np.hypot(p[0], p[1]) ** 2 + max(abs(p[2]) - h, 0.0) ** 2 <= r * r:
            out.append(p)
    return 0.9 * np.asarray(out)


_VIS_FN = None


def _visibility_fn():
    global _VIS_FN
    if _VIS_FN is None:
        import jax
        import jax.numpy as jnp

        from rfusion_jax.camera import ray_scene

        @jax.jit
        def vis(scene, target, cams, points, cone_cos):
            slot = jnp.arange(scene.active.shape[0])
            others = scene.replace(active=scene.active & (slot != target))
            alone = scene.replace(active=slot == target, table_active=jnp.zeros((), bool))

            def ray(c, p):
                d = p - c
                t_target, t_other = ray_scene(alone, c, d), ray_scene(others, c, d)
                in_view = -d[2] >= cone_cos * jnp.linalg.norm(d)
                return jnp.isfinite(t_target) & (t_target <= t_other) & in_view

            return jax.vmap(jax.vmap(ray, (None, 0)), (0, None))(cams, points)
        _VIS_FN = vis
    return _VIS_FN


def target_visibility(scene: Scene, target: int, cams: np.ndarray, rng, cfg) -> np.ndarray:
    """(C, P) bool: from camera c, the ray to interior point p of the target meets the target
    before anything else, within a top-down camera's field of view (at the best yaw)."""
    import jax
    import jax.numpy as jnp
    local = _interior_points(rng, int(scene.geom_type[target]), np.asarray(scene.size[target]),
                             cfg.scenes.visibility_points)
    points = np.asarray(scene.pos[target]) + local @ np.asarray(scene.rot[target]).T
    s = jax.tree.map(jnp.asarray, scene)
    return np.asarray(_visibility_fn()(s, jnp.asarray(target), jnp.asarray(cams, jnp.float32),
                                       jnp.asarray(points, jnp.float32), view_cone_cos(cfg)))


# --- Tags ----------------------------------------------------------------------------------------

def _unit(rng) -> np.ndarray:
    d = rng.standard_normal(3)
    return d / np.linalg.norm(d)


def surface_tag(rng, geom_type: int, size: np.ndarray, pos: np.ndarray, rot: np.ndarray):
    """A tag on the primitive's surface: (position, unit dipole axis) in world.

    The point is uniform over the surface area, moved 1 mm inwards along the normal so that it
    lies inside the object; the dipole axis is a uniformly random direction in the tangent plane
    (a flat tag stuck on the surface).
    """
    size = np.asarray(size, float)
    if geom_type == GEOM_SPHERE:
        n = _unit(rng)
        p = size[0] * n
    elif geom_type == GEOM_CAPSULE:
        r, h = size[0], size[1]
        if rng.uniform() < (4 * np.pi * r * h) / (4 * np.pi * r * h + 4 * np.pi * r * r):
            phi, z = rng.uniform(0, 2 * np.pi), rng.uniform(-h, h)
            n = np.array([np.cos(phi), np.sin(phi), 0.0])
            p = np.array([r * n[0], r * n[1], z])
        else:
            n = _unit(rng)
            p = r * n + np.array([0.0, 0.0, h * np.sign(n[2])])
    else:
        areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
        k = int(rng.choice(3, p=areas / areas.sum()))
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        p = rng.uniform(-1, 1, 3) * size
        p[k] = sign * size[k]
        n = np.zeros(3)
        n[k] = sign
    a = _unit(rng)
    a -= (a @ n) * n
    a /= np.linalg.norm(a)
    rot = np.asarray(rot, float)
    return np.asarray(pos, float) + rot @ (p - 0.001 * n), rot @ a


# --- Banks ---------------------------------------------------------------------------------------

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
_ARRAYS = {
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
    """Settled scenes of one category in `max_objects` slots (numpy arrays, see `_ARRAYS`).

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
                    tag_axis=jnp.asarray(self.tag_axis[i, target]))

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
                    tag_axis=jnp.asarray(self.tag_axis[idx, tgt]))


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
    wave (NLOS covers, `_cover`) in another; final (qpos, qvel) per scene."""
    q, v = settle(models, np.stack([d.qpos.reshape(-1) for d in drops]), steps, backend)
    second = [k for k, d in enumerate(drops) if np.any(d.wave > 0)]
    if second:
        starts = [_cover(drops[k], _posed_scene(models[k], q[k], drops[k], cfg), q[k],
                         _rng(category, seed, indices[k], attempts[k], 3)).reshape(-1)
                  for k in second]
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
    why = _accept(category, drop, scene, cfg, _rng(category, seed, index, attempt, 1))
    if why:
        return None, why
    rng = _rng(category, seed, index, attempt, 2)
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
    """
    _category_code(category)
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
              "generator_version": GENERATOR_VERSION, "category": category, "seed": int(seed),
              "start": int(start), "count": int(count), "max_objects": _num_slots(category, cfg),
              "settle_steps": steps, "backend": backend, "config_hash": bank_config_hash(cfg),
              "library": [it.name for it in LIBRARY]}
    arrays = {k: np.stack([np.asarray(results[i][k]) for i in range(count)]).astype(dt)
              for k, (dt, _) in _ARRAYS.items()}
    return Bank(header=header, **arrays)


def save_bank(bank: Bank, path: str | Path) -> Path:
    """Writes the bank as a compressed `.npz` (JSON header as uint8, with `sha256` over the
    header and every array) atomically; returns path."""
    arrays = {k: np.asarray(getattr(bank, k)).astype(dt) for k, (dt, _) in _ARRAYS.items()}
    header = with_checksum({**bank.header, "format_version": BANK_FORMAT_VERSION}, arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(),
                                                  np.uint8), **arrays)
    return write_atomic(path, buf.getvalue())


def load_bank(path: str | Path, expect_category: str | None = None, cfg=None) -> Bank:
    """Loads a bank written by `save_bank`, without pickle, checking every field.

    Raises BankError naming the field for: an unreadable, truncated or corrupt file, a missing
    or malformed header or array, a wrong dtype or shape, another format or generator version, a
    category other than `expect_category`, (when `cfg` is given) another config hash, or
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
    if header["generator_version"] != GENERATOR_VERSION:
        raise BankError(path, "header.generator_version", f"expected {GENERATOR_VERSION}, got "
                        f"{header['generator_version']} (regenerate the bank: see "
                        f"data/README.md)")
    if header["library"] != [it.name for it in LIBRARY]:
        raise BankError(path, "header.library", "the object library differs from this code's")
    category = header["category"]
    if category != TRAIN and category not in CATEGORIES:
        raise BankError(path, "header.category", f"unknown category {category!r}")
    if expect_category is not None and category != expect_category:
        raise BankError(path, "header.category", f"expected {expect_category!r}, "
                                                 f"got {category!r}")
    if cfg is not None and header["config_hash"] != bank_config_hash(cfg):
        raise BankError(path, "header.config_hash", f"bank made with config "
                        f"{header['config_hash']}, this config is {bank_config_hash(cfg)}")
    dims = {"N": header["count"], "M": header["max_objects"]}
    arrays = {}
    for key, (dt, shape) in _ARRAYS.items():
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
