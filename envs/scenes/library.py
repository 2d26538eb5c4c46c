"""The object library: 15 everyday items, each one MuJoCo primitive geom, and the fixed slot
layout of a bank (`slot_layout`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_SPHERE,
)


@dataclasses.dataclass(frozen=True)
class Item:
    """One everyday item as a single MuJoCo primitive (size is MuJoCo's geom size)."""

    name: str
    geom_type: int                 # GEOM_SPHERE, GEOM_CAPSULE or GEOM_BOX
    size: tuple[float, ...]        # sphere (r,), capsule (r, half-length), box half-extents (m)
    mass: float                    # kg
    friction: float                # sliding friction coefficient
    material: str                  # a key of MATERIALS: what the RF channel sees (issue 17)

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


# (refractive index n, attenuation α in Np/m) at about 1 GHz of what each item is made of, for
# the RF channel's chords through items (rfusion_jax/channel.py: fresnel_transmission).
MATERIALS: dict[str, tuple[float, float]] = {
    "paper": (1.55, 0.8),    # cardboard/paper n 1.5-1.6 (issue 17), loss tangent ≈ 0.05
    "plastic": (1.5, 0.05),  # PE/PP/ABS n ≈ 1.5 (issue 17), loss tangent ≈ 0.001
    "water": (8.9, 5.0),     # liquid water at 1 GHz: Debye model (Liebe 1991), as issue 17
    "metal": (1.0, 1e3),     # a conductor: nothing passes (skin depth of µm)
    "fabric": (1.2, 0.3),    # cloth, foam and fibre fill: mostly air; an assumption
}

LIBRARY: tuple[Item, ...] = (
    Item("chalk_box", GEOM_BOX, (0.045, 0.03, 0.02), 0.12, 0.6, "paper"),       # 9 x 6 x 4 cm
    Item("water_bottle", GEOM_CAPSULE, (0.035, 0.075), 0.50, 0.5, "water"),  # 7 x 22 cm
    Item("tissue_box", GEOM_BOX, (0.12, 0.06, 0.05), 0.25, 0.5, "paper"),        # 24 x 12 x 10 cm
    Item("tennis_ball", GEOM_SPHERE, (0.033,), 0.058, 0.8, "plastic"),             # 6.6 cm
    Item("soda_can", GEOM_CAPSULE, (0.033, 0.028), 0.37, 0.4, "metal"),          # 6.6 x 12.2 cm
    Item("toy_block", GEOM_BOX, (0.02, 0.02, 0.02), 0.03, 0.7, "plastic"),         # 4 cm cube
    Item("tape_roll", GEOM_CAPSULE, (0.03, 0.012), 0.12, 0.6, "plastic"),          # 6 x 8.4 cm roll
    Item("work_glove", GEOM_BOX, (0.10, 0.05, 0.015), 0.08, 0.9, "fabric"),  # 20 x 10 x 3 cm
    Item("toy_ball", GEOM_SPHERE, (0.06,), 0.10, 0.8, "plastic"),                  # 12 cm
    Item("paperback", GEOM_BOX, (0.10, 0.07, 0.015), 0.35, 0.5, "paper"),        # 20 x 14 x 3 cm
    Item("screwdriver", GEOM_CAPSULE, (0.015, 0.075), 0.10, 0.5, "metal"),       # 3 x 18 cm
    Item("sponge", GEOM_BOX, (0.05, 0.035, 0.02), 0.02, 1.0, "fabric"),           # 10 x 7 x 4 cm
    Item("marker", GEOM_CAPSULE, (0.015, 0.05), 0.03, 0.5, "plastic"),             # 3 x 13 cm
    Item("plush_toy", GEOM_SPHERE, (0.045,), 0.06, 0.9, "fabric"),                # 9 cm
    Item("wrench", GEOM_BOX, (0.09, 0.018, 0.015), 0.20, 0.4, "metal"),          # 18 x 3.6 x 3 cm
)



def slot_layout(max_objects: int) -> np.ndarray:
    """(max_objects,) int32 geom type of each slot: the library's types, interleaved, repeated."""
    order = np.array([it.geom_type for it in LIBRARY], np.int32)
    return order[np.arange(max_objects) % len(LIBRARY)]


def slot_materials(item: np.ndarray) -> np.ndarray:
    """(..., M, 2) float32 (n, α) of each slot's item (`MATERIALS`), from the bank's `item`
    indices (..., M); a slot without an item (index < 0) is air (1, 0)."""
    table = np.array([MATERIALS[it.material] for it in LIBRARY] + [(1.0, 0.0)], np.float32)
    item = np.asarray(item)
    return table[np.where(item >= 0, item, len(LIBRARY))]


def items_of(geom_type: int, ok: Callable[[Item], bool] = lambda it: True) -> list[int]:
    return [k for k, it in enumerate(LIBRARY) if it.geom_type == geom_type and ok(it)]
