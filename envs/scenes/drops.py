"""Drops: the initial conditions of one scene (`sample_drop`), deterministic from (category, seed,
scene index, attempt), and the second wave's poses once the first has settled: the boxes laid
over a covered NLOS target (`cover_target`) or a buried target's pile dropped onto it
(`drop_onto`)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs.scenes.library import LIBRARY, Item, items_of, slot_layout
from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_SPHERE,
    Scene,
)

TRAIN = "train"
CATEGORIES = ("los_scattered", "los_one_pile", "nlos_one_pile", "nlos_two_piles",
              "nlos_big_small_pile")   # Fig. 7; the NLOS targets lie under flat covers
BURIED = "_buried"       # suffix: the NLOS category with its target buried by the drop itself
BURIED_CATEGORIES = tuple(c + BURIED for c in CATEGORIES if c.startswith("nlos"))
EVAL_CATEGORIES = (*CATEGORIES, *BURIED_CATEGORIES)
NLOS_TARGET_MAX = 0.10   # NLOS targets: items at most this long (m), not balls (they roll out)
NLOS_COVERS = 2          # NLOS: flat boxes laid over the target (§7: hidden by a larger item)
BURIED_COVERS = 1        # buried: one such box dropped onto it before its pile (§7: "at least
                         # another larger item"; §9.3: two picks, the optimum, in two piles)
NLOS_COVER_WIDTH = 0.10  # each at least this wide (m) in its narrower direction
NLOS_OVER_SPREAD = 0.01  # buried: σ of the covers' drop points about the target (m)
NLOS_MIN_DISTRACTORS = 10  # NLOS piles hold 10-15 items (§9.5: "similar number of items")
_GAP = 0.003             # vertical clearance between bounding spheres at the drop (m)
_CANDIDATES = 6          # x-y draws per object; the lowest resting drop height wins (compact piles)
_PARK = (3.0, 3.0)       # unused slots rest on the table from here on, far outside the workspace
_SQ = np.sqrt(0.5)
_LYING = np.array([_SQ, 0.0, _SQ, 0.0])   # capsule axis z turned onto x: lying on its side


@dataclasses.dataclass(frozen=True)
class Drop:
    """Initial conditions of one scene (numpy)."""

    items: np.ndarray   # (M,) int32 library index of each slot
    used: np.ndarray    # (M,) bool: dropped (False: parked outside the workspace)
    qpos: np.ndarray    # (M, 7) free-joint position and quaternion (w, x, y, z)
    target: int         # designated target slot, -1 for training scenes (any may be)
    piles: np.ndarray   # (P, 2) pile centres (x, y), P = 0 for scattered scenes; NLOS: the
                        # target's pile first
    wave: np.ndarray    # (M,) int32: 0 dropped at once; 1 placed after the first settling


def category_code(category: str) -> int:
    if category == TRAIN:
        return 0
    if category not in EVAL_CATEGORIES:
        raise ValueError(f"unknown scene category {category!r}; known: "
                         f"{[TRAIN, *EVAL_CATEGORIES]}")
    return 1 + EVAL_CATEGORIES.index(category)


def scenario(category: str) -> str:
    """The Fig. 7 scenario a category stands for: a buried category's covered twin, else itself
    (`TRAIN` for training banks)."""
    category_code(category)
    return category.removesuffix(BURIED)


def drop_rng(category: str, seed: int, index: int, attempt: int,
             stream: int) -> np.random.Generator:
    """The random generator of one drop's draws, seeded by (seed, index, attempt, category).

    Args:
      category: the scene category (`category_code`).
      seed: the bank's seed.
      index: the scene's index within the bank.
      attempt: the drop attempt number.
      stream: which draws: 0 the drop itself, 1 the acceptance test, 2 the tags, 3 the second
        wave (covers, `cover_target`; a buried target's pile, `drop_onto`).

    Returns:
      A numpy `Generator`, the same for the same arguments.
    """
    return np.random.default_rng([int(seed), int(index), int(attempt), category_code(category),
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


def num_slots(category: str, cfg) -> int:
    return cfg.scenes.train_objects if category == TRAIN else cfg.scenes.eval_slots


def sample_drop(category: str, seed: int, index: int, attempt: int, cfg) -> Drop:
    """Initial conditions of scene `index` of a bank, try number `attempt` (deterministic).

    Training (§6.2): 0 to `max_piles` piles (0: scattered over the table), every object assigned
    to a random pile and dropped from a random pose about its centre. Evaluation (§7, Fig. 7):
    5-15 distractors plus a target; LOS categories drop the target last (scattered, or on top of
    the pile). NLOS ones (§7: "fully occluded by at least another larger item in the pile") lay a
    small target (<= NLOS_TARGET_MAX long) flat at a pile's centre, drop the rest of the pile
    around it and, once settled, lay two larger flat boxes over it (`cover_target`). Their buried
    versions (`BURIED_CATEGORIES`, generator version 3) lay the target flat at a drop point of
    its pile (N(centre, σ of the pile's drops), not its centre), drop one such box
    (`BURIED_COVERS`) lying flat at a random yaw from straight above it, and the rest of its
    pile in a second wave from random poses about the pile's centre onto the settled target
    (`drop_onto`); in two-pile scenes the target's pile is either of the two (a fair draw: in
    big-and-small scenes the small one half of the time). The target's pile is `piles[0]`.
    (Without the box a drop hides the target from every camera too seldom to generate a bank:
    data/README.md.)

    Args:
      category: `TRAIN` or one of `EVAL_CATEGORIES`.
      seed: the bank's seed.
      index: the scene's index within the bank.
      attempt: the drop attempt number (a failed drop is retried with the next).
      cfg: the whole config (workspace bounds, scenes section).

    Returns:
      A `Drop` of M = `num_slots(category, cfg)` slots: items, used, qpos (M, 7) (m and unit
      quaternions), target, pile centres (P, 2) m and waves.
    """
    sc = cfg.scenes
    rng = drop_rng(category, seed, index, attempt, 0)
    m = num_slots(category, cfg)
    layout = slot_layout(m)
    items = np.array([items_of(t)[0] for t in layout], np.int32)   # parked slots' items
    used = np.zeros(m, bool)
    wave = np.zeros(m, np.int32)
    qpos = np.zeros((m, 7))
    placer = _Placer(rng, cfg.workspace.lower, cfg.workspace.upper)

    def drop(slot, item, centre, spread, candidates=_CANDIDATES, flat=False):
        items[slot], used[slot] = item, True
        qpos[slot, :3] = placer.place(LIBRARY[item].rbound, centre, spread, candidates)
        qpos[slot, 3:] = (_rest_pose(LIBRARY[item], rng.uniform(0, 2 * np.pi))[1] if flat
                          else _random_quat(rng))

    def pick_item(slot, ok=lambda it: True):
        choices = items_of(int(layout[slot]), ok)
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
        kind = scenario(category)
        buried, nlos = category != kind, kind.startswith("nlos")
        lo_dis = max(sc.min_distractors, min(NLOS_MIN_DISTRACTORS, sc.max_distractors)) \
            if nlos else sc.min_distractors
        n_dis = int(rng.integers(lo_dis, sc.max_distractors + 1))
        small = (lambda it: it.extents.max() <= NLOS_TARGET_MAX
                 and it.geom_type != GEOM_SPHERE) if nlos else (lambda it: True)
        slots = [int(s) for s in rng.permutation(m)]
        target = next(s for s in slots if items_of(int(layout[s]), small))
        t_item = pick_item(target, small)
        others = [s for s in slots if s != target][:n_dis]
        n_piles = {"los_scattered": 0, "los_one_pile": 1, "nlos_one_pile": 1,
                   "nlos_two_piles": 2, "nlos_big_small_pile": 2}[kind]
        centres = _pile_centres(rng, n_piles, cfg)
        if kind == "nlos_two_piles":
            n_first = (n_dis + 1) // 2
        elif kind == "nlos_big_small_pile":
            n_first = max(n_dis - max(2, n_dis // 4), 2)
        else:
            n_first = n_dis
        first, second = others[:n_first], others[n_first:]
        if buried and n_piles == 2 and rng.integers(2):
            first, second = second, first   # the target's pile: either one, of either size
        covers = []
        if nlos:  # the target flat on the table: at a drop point of its pile if buried, else at
            # the pile's centre; larger boxes flat on top
            t = LIBRARY[t_item]
            sigma = _spread(cfg, len(first)) if buried else 0.01
            xy = centres[0] + sigma * rng.standard_normal(2)
            z, q = _rest_pose(t, rng.uniform(0, 2 * np.pi))
            items[target], used[target] = t_item, True
            qpos[target] = np.concatenate([[xy[0], xy[1], z + _GAP], q])
            placer.add(qpos[target, :3], t.rbound)
            longer = lambda it: (it.geom_type == GEOM_BOX
                                 and np.sort(it.extents)[1] >= NLOS_COVER_WIDTH)
            covers = [s for s in first if items_of(int(layout[s]), longer)][
                :BURIED_COVERS if buried else NLOS_COVERS]
        if buried:  # the cover falls flat onto the target; the rest of its pile onto it later
            for c in covers:
                drop(c, pick_item(c, longer), qpos[target, :2], NLOS_OVER_SPREAD, candidates=1,
                     flat=True)
            for s in [s for s in first if s not in covers]:  # `drop_onto`
                items[s], used[s], wave[s] = pick_item(s), True, 1
        else:
            for s in [s for s in first if s not in covers]:
                drop(s, pick_item(s), centres[0] if n_piles else None, _spread(cfg, n_first))
            for c in covers:  # the second wave: laid flat over the settled target (`cover_target`)
                items[c], used[c], wave[c] = pick_item(c, longer), True, 1
        for s in second:
            drop(s, pick_item(s), centres[1], _spread(cfg, len(second)))
        if not nlos:  # LOS: the target comes last, scattered or onto the pile
            drop(target, t_item, centres[0] if n_piles else None, _spread(cfg, n_dis))
    for j in np.flatnonzero(~used | (wave > 0)):  # parked at rest, far away
        z, q = _rest_pose(LIBRARY[items[j]], 0.0)
        qpos[j] = np.concatenate([[_PARK[0] + 0.6 * j, _PARK[1], z], q])
    return Drop(items=items, used=used, qpos=qpos, target=int(target), piles=centres, wave=wave)


def top_height(geom_type: int, size: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> float:
    """Highest z of a posed primitive."""
    if geom_type == GEOM_BOX:
        return float(pos[2] + np.abs(rot[2]) @ size)
    if geom_type == GEOM_CAPSULE:
        return float(pos[2] + size[0] + size[1] * abs(rot[2, 2]))
    return float(pos[2] + size[0])


def drop_onto(drop: Drop, scene: Scene, qpos: np.ndarray, rng, cfg) -> np.ndarray:
    """(M, 7) poses of the second wave: each object dropped from a random pose about the first
    pile's centre (the target's) onto the settled first wave (`scene`'s active slots), at the
    lowest of a few drop points (N(centre, σ of a pile of the wave's size)) clear of the bounding
    spheres of what lies there and of the wave's earlier objects, as the first wave is dropped,
    so that a buried target's pile falls onto it in a compact heap (§7)."""
    qpos = np.array(qpos, float).reshape(-1, 7)
    placer = _Placer(rng, cfg.workspace.lower, cfg.workspace.upper)
    for j in np.flatnonzero(scene.active):
        placer.add(np.asarray(scene.pos[j], float), LIBRARY[int(drop.items[j])].rbound)
    later = np.flatnonzero(drop.wave == 1)
    for c in later:
        qpos[c, :3] = placer.place(LIBRARY[int(drop.items[c])].rbound, drop.piles[0],
                                   _spread(cfg, len(later)))
        qpos[c, 3:] = _random_quat(rng)
    return qpos


def cover_target(drop: Drop, scene: Scene, qpos: np.ndarray, rng) -> np.ndarray:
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
        floor = max([top_height(int(scene.geom_type[j]), np.asarray(scene.size[j], float),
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
