"""MuJoCo models of primitives as fixed `Scene` slots (`scene_from_mujoco`)."""

from __future__ import annotations

import mujoco
import numpy as np

from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_CYLINDER,
    GEOM_ELLIPSOID,
    GEOM_PLANE,
    GEOM_SPHERE,
    Scene,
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
