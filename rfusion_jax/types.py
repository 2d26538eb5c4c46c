"""Pytrees that several modules share: frozen dataclasses registered with JAX.

`pytree_dataclass` and `static_field` declare them; the shared ones are `RangeReading`,
`Estimate`, `Scene` (with `static_slot_types` and `with_slot_types`), `Intrinsics`, `VoxelGrid`
and `GraspPose`.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """A frozen dataclass registered with JAX, with `.replace(**changes)`: its fields are pytree
    leaves, except those declared with `static_field()`, which are static structure (hashable,
    part of the tree's definition, hence of every trace)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = dataclasses.replace
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static")]
    data = [f.name for f in fields if not f.metadata.get("static")]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def static_field(default=None):
    """A `pytree_dataclass` field that is static structure rather than a leaf."""
    return dataclasses.field(default=default, metadata={"static": True})


@pytree_dataclass
class RangeReading:
    """One round-trip range measurement (§3 Step 1).

    `round_trip` is 0 where invalid; `snr_db` is kept (the rotation rule of §4.3 reads it) and is
    0 only for non-finite input.
    """

    round_trip: jax.Array  # () m: ‖p - tx‖ + ‖p - rx‖ plus noise
    snr_db: jax.Array      # () dB
    valid: jax.Array       # () bool: snr_db >= threshold and finite


@pytree_dataclass
class Estimate:
    """A trilateration result (§4.3)."""

    position: jax.Array   # (3,) m, always finite
    residuals: jax.Array  # (N,) m, signed bistatic residuals; 0 in invalid slots
    inliers: jax.Array    # (N,) bool: valid and not rejected as outliers
    ok: jax.Array         # () bool: enough inliers and a well-conditioned fix


# --- Scene geometry, camera and voxel grid (camera.py, cloud.py, fusion.py, envs/scenes/) ---

# MuJoCo's mjtGeom codes, so that a MuJoCo model converts slot for slot.
GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX = 0, 2, 3, 4, 5, 6


@pytree_dataclass
class Scene:
    """Primitive scene geometry in `max_objects` fixed slots plus the table plane z = 0.

    Slot fields follow MuJoCo: `size` is geom_size (sphere (r, ·, ·), capsule and cylinder
    (r, half-length, ·), ellipsoid and box half-extents; plane (half-x, half-y, ·), 0 meaning
    unbounded), `rot` is geom_xmat as a world-from-geom matrix. Inactive slots are ignored.
    The table is the plane z = 0 seen from above (one-sided, as MuJoCo's planes are), bounded to
    |x| <= table_half[0], |y| <= table_half[1] where those are > 0.
    """

    geom_type: jax.Array   # (M,) int32 mjtGeom code: 0 plane, 2 sphere, 3 capsule, 4 ellipsoid,
    #                        5 cylinder, 6 box
    size: jax.Array        # (M, 3) m, MuJoCo geom_size
    pos: jax.Array         # (M, 3) m, geom centre in world
    rot: jax.Array         # (M, 3, 3) world-from-geom rotation
    active: jax.Array      # (M,) bool
    table_active: jax.Array  # () bool: the table plane z = 0 is present
    table_half: jax.Array  # (2,) m: table half-extents in x, y; 0 = unbounded
    slot_types: tuple[int, ...] | None = static_field()  # geom_type, static, where known


def static_slot_types(geom_type) -> tuple[int, ...] | None:
    """The slot layout of a concrete `geom_type` (M,) or (B, M) as a tuple of ints, when every
    scene of the batch has the same one; else None."""
    import numpy as np

    types = np.asarray(geom_type).reshape(-1, np.shape(geom_type)[-1])
    return tuple(int(t) for t in types[0]) if np.all(types == types[:1]) else None


def with_slot_types(scene: Scene) -> Scene:
    """`scene` with `slot_types` read from its concrete `geom_type` (`static_slot_types`)."""
    return scene.replace(slot_types=static_slot_types(scene.geom_type))


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention (docs/architecture.md §2); static and hashable.

    Pixel (u, v) has its centre at integer coordinates, so the image spans u ∈ [-0.5, W - 0.5];
    its ray in the optical frame (z forward, x right, y down) is ((u - cx)/fx, (v - cy)/fy, 1).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float) -> Intrinsics:
        """Intrinsics whose image edges (u = -0.5, W - 0.5) span the given fields of view."""
        import math

        fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2)
        return cls(int(width), int(height), fx, fy, (width - 1) / 2, (height - 1) / 2)

    @classmethod
    def d415(cls, width: int = 64, height: int = 40) -> Intrinsics:
        """RealSense D415-like: 65° x 40° field of view at any resolution (§6.1)."""
        return cls.from_fov(width, height, 65.0, 40.0)


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """A static axis-aligned voxel grid over `bounds` = (lower (3,), upper (3,)) in metres.

    Voxels are cubes of edge `resolution`; per axis n = ceil(extent / resolution) (to within
    1e-6, so 0.7 m at 1 cm is 70). Voxel (i, j, k) has centre lower + (index + 0.5) * resolution
    and flat index (i * ny + j) * nz + k; grid states are flat (V,) arrays in that order.
    """

    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    resolution: float

    @property
    def shape(self) -> tuple[int, int, int]:
        import math

        lo, hi = self.bounds
        return tuple(max(1, int(math.ceil((h - lo_) / self.resolution - 1e-6)))
                     for lo_, h in zip(lo, hi))

    @property
    def num_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    def centres(self):
        """(V, 3) float32 numpy array of voxel centres, flat order (a constant under jit)."""
        import numpy as np

        axes = [lo_ + (np.arange(n) + 0.5) * self.resolution
                for lo_, n in zip(self.bounds[0], self.shape)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        return grid.reshape(-1, 3).astype(np.float32)


@pytree_dataclass
class GraspPose:
    """A top-down parallel-jaw grasp in the world frame (§5): what the grasp planner
    (`agents/grasping/planner.py`) hands to the retrieval loop (`envs/retrieval.py`) and to the
    robot.

    The fingers close along the horizontal line through `centre` at angle `yaw` from world x
    (closing direction (cos yaw, sin yaw, 0)); yaw and yaw + π are the same grasp.
    """

    centre: jax.Array   # (3,) m: grasp point (fingertip centre) in world
    yaw: jax.Array      # () rad: closing direction about world z
    width: jax.Array    # () m: opening before closing, <= the gripper's stroke
    quality: jax.Array  # () GG-CNN quality in [0, 1] at the chosen pixel
    valid: jax.Array    # () bool: a grasp was found (inside the attention mask, finite depth)
