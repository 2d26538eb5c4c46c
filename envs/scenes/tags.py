"""Tags: a tag placed on an item's surface (`surface_tag`)."""

from __future__ import annotations

import numpy as np

from rfusion_jax.types import (
    GEOM_CAPSULE,
    GEOM_SPHERE,
)


def _unit(rng) -> np.ndarray:
    d = rng.standard_normal(3)
    return d / np.linalg.norm(d)


def surface_tag(rng, geom_type: int, size: np.ndarray, pos: np.ndarray, rot: np.ndarray):
    """A tag on the primitive's surface: (position, unit dipole axis) in world.

    The point is uniform over the surface area, moved 1 mm inwards along the normal so that it
    lies inside the object; the dipole axis is a uniformly random direction in the tangent plane
    (a flat tag stuck on the surface).

    Args:
      rng: numpy `Generator` of the draws.
      geom_type: MuJoCo geom type: sphere, capsule, otherwise treated as a box.
      size: (3,) MuJoCo geom_size (m).
      pos: (3,) geom centre (m, world).
      rot: (3, 3) world-from-geom rotation.

    Returns:
      (position, axis): (3,) float64 tag position (m, world) and (3,) unit dipole axis.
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
