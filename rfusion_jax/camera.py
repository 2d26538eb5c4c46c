"""Wrist depth camera: analytic ray casting of primitive scenes, and deprojection (§3 Step 2).

`render_depth` intersects every pixel ray with every scene slot (inactive slots read +inf) and
the table plane and keeps the nearest hit. Each primitive follows MuJoCo's own ray routines
(`mj_ray`, engine_ray.c) face for face, so that MuJoCo's C ray caster is the test reference:
planes are one-sided (hit from their +z side only) and a ray counts hits at parameter t >= 0.
Written for one image; callers vmap (or `lax.map`) over scenes and cameras.

Cost: the routines work on rays by components in elementwise operations, so a slot's test of a
whole image is one fused loop over the pixels with the running minimum carried between slots.
When the scene's slot layout is static (`Scene.slot_types`, which scene banks carry), each slot
runs only its own primitive, grouped by type as `mjx.ray` groups geoms; otherwise every routine
runs for every slot and the slot's own is selected (`ray_geom`).

Also offers `deproject` (a depth image to world points), `ray_scene` and the per-primitive
`ray_*` routines, the chords of segments through slots (`segment_chord`, `slot_chords`, for
the RF channel's paths through items), `pixel_rays`, `add_depth_noise`,
`intrinsics_from_config`, and the camera rotations `look_at` and `top_down_rotation`.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.config import CameraConfig
from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_CYLINDER,
    GEOM_ELLIPSOID,
    GEOM_PLANE,
    GEOM_SPHERE,
    Intrinsics,
    Scene,
)

_MINVAL = 1e-15  # MuJoCo's mjMINVAL: a direction component below this counts as zero
_INF = jnp.inf


def intrinsics_from_config(cfg: CameraConfig) -> Intrinsics:
    """Intrinsics of the configured camera (size and field of view)."""
    return Intrinsics.from_fov(cfg.width, cfg.height, cfg.hfov_deg, cfg.vfov_deg)


def pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(H*W, 3) float32 optical-frame rays ((u - cx)/fx, (v - cy)/fy, 1), row-major over (v, u).

    A numpy array, for host-side references; jitted code builds the same rays from iotas
    (`_pixel_ray_xy`), so that no image-sized constant is folded into a compiled program.
    """
    v, u = np.meshgrid(np.arange(intrinsics.height), np.arange(intrinsics.width), indexing="ij")
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones_like(u, dtype=np.float64)], axis=-1)
    return rays.reshape(-1, 3).astype(np.float32)


def _pixel_ray_xy(intrinsics: Intrinsics) -> tuple[jax.Array, jax.Array]:
    """The optical-frame ray components ((u - cx)/fx, (v - cy)/fy) of every pixel, (H*W,) each,
    row-major over (v, u); the third component is 1."""
    p = jnp.arange(intrinsics.height * intrinsics.width)
    u, v = p % intrinsics.width, p // intrinsics.width
    return ((u - intrinsics.cx) / intrinsics.fx).astype(jnp.float32), \
        ((v - intrinsics.cy) / intrinsics.fy).astype(jnp.float32)


# --- Ray-primitive intersection in the geom's own frame; d need not be unit. ---------------------
# Each routine takes the ray by components, o = (ox, oy, oz) and d = (dx, dy, dz), where every
# component is a scalar (one ray) or an array (many rays, broadcast together), and is written
# in elementwise operations only, so that a whole image of rays against every slot compiles
# into one fused loop. Each returns the smallest t >= 0 with o + t d on the surface, or +inf.

def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _hit(t, ok):
    """t where the candidate is accepted and t >= 0, else +inf."""
    return jnp.where(ok & (t >= 0), t, _INF)


def _quadratic(a, b, c):
    """Both roots of a t² + 2 b t + c = 0 and whether they exist (MuJoCo's ray_quad)."""
    det = b * b - a * c
    ok = (det >= _MINVAL) & (a > _MINVAL)
    sq = jnp.sqrt(jnp.where(ok, det, 1.0))
    a_safe = jnp.where(ok, a, 1.0)
    return (-b - sq) / a_safe, (-b + sq) / a_safe, ok


def _ray_quad_choice(t0, t1, ok):
    """MuJoCo's ray_quad answer: the smaller root if >= 0, else the larger, else none."""
    return jnp.where(~ok, -1.0, jnp.where(t0 >= 0, t0, t1))


def ray_plane(size, o, d):
    """One-sided plane z = 0, hit only from z > 0; bounded by |x| <= size[0], |y| <= size[1]
    where those are > 0."""
    toward = d[2] < -_MINVAL
    t = -o[2] / jnp.where(toward, d[2], -1.0)
    inside = ((size[0] <= 0) | (jnp.abs(o[0] + t * d[0]) <= size[0])) & \
             ((size[1] <= 0) | (jnp.abs(o[1] + t * d[1]) <= size[1]))
    return _hit(t, toward & inside)


def ray_sphere(size, o, d):
    """Sphere of radius size[0] at the origin."""
    t0, t1, ok = _quadratic(_dot(d, d), _dot(o, d), _dot(o, o) - size[0] ** 2)
    return _hit(_ray_quad_choice(t0, t1, ok), ok)


def ray_ellipsoid(size, o, d):
    """Ellipsoid with semi-axes size (x/a)² + (y/b)² + (z/c)² = 1."""
    s = [1.0 / size[k] ** 2 for k in range(3)]
    t0, t1, ok = _quadratic(_dot(s, [d[k] * d[k] for k in range(3)]),
                            _dot(s, [d[k] * o[k] for k in range(3)]),
                            _dot(s, [o[k] * o[k] for k in range(3)]) - 1.0)
    return _hit(_ray_quad_choice(t0, t1, ok), ok)


def _round_side(size, o, d):
    """The side x² + y² = r² between z = ±h: MuJoCo's choice of root, then the height check."""
    t0, t1, ok = _quadratic(d[0] ** 2 + d[1] ** 2, d[0] * o[0] + d[1] * o[1],
                            o[0] ** 2 + o[1] ** 2 - size[0] ** 2)
    t = _ray_quad_choice(t0, t1, ok)
    return _hit(t, ok & (jnp.abs(o[2] + t * d[2]) <= size[1]))


def ray_capsule(size, o, d):
    """Capsule of radius size[0] and half-length size[1] along z: side plus two half-spheres."""
    t = _round_side(size, o, d)
    dd = _dot(d, d)
    for sign in (1.0, -1.0):
        oc = (o[0], o[1], o[2] - sign * size[1])
        t0, t1, ok = _quadratic(dd, _dot(d, oc), _dot(oc, oc) - size[0] ** 2)
        for root in (t0, t1):  # either root on the half beyond the side
            t = jnp.minimum(t, _hit(root, ok & (sign * (o[2] + root * d[2]) >= size[1])))
    return t


def ray_cylinder(size, o, d):
    """Cylinder of radius size[0] and half-height size[1] along z: flat faces plus side."""
    t = _round_side(size, o, d)
    axial = jnp.abs(d[2]) > _MINVAL
    dz = jnp.where(axial, d[2], 1.0)
    for sign in (-1.0, 1.0):
        t_cap = (sign * size[1] - o[2]) / dz
        px, py = o[0] + t_cap * d[0], o[1] + t_cap * d[1]
        t = jnp.minimum(t, _hit(t_cap, axial & (px**2 + py**2 <= size[0] ** 2)))
    return t


def ray_box(size, o, d):
    """Box of half-extents size: each of the six faces, accepted inside its rectangle."""
    t = _INF
    for k in range(3):
        j, m = (k + 1) % 3, (k + 2) % 3                        # the coordinates off the face axis
        axial = jnp.abs(d[k]) > _MINVAL
        dk = jnp.where(axial, d[k], 1.0)
        for sign in (-1.0, 1.0):
            t_face = (sign * size[k] - o[k]) / dk
            inside = (jnp.abs(o[j] + t_face * d[j]) <= size[j]) & \
                     (jnp.abs(o[m] + t_face * d[m]) <= size[m])
            t = jnp.minimum(t, _hit(t_face, axial & inside))
    return t


RAY_ROUTINES = {GEOM_PLANE: ray_plane, GEOM_SPHERE: ray_sphere, GEOM_CAPSULE: ray_capsule,
                GEOM_ELLIPSOID: ray_ellipsoid, GEOM_CYLINDER: ray_cylinder, GEOM_BOX: ray_box}


def ray_geom(geom_type, size, o, d):
    """Ray parameter of the first hit with a primitive of MuJoCo type `geom_type` (traced), or
    +inf: every routine is evaluated and the slot's own kept (for a type known statically, call
    `RAY_ROUTINES[geom_type]` instead)."""
    t = _INF
    for code, routine in RAY_ROUTINES.items():
        t = jnp.where(geom_type == code, routine(size, o, d), t)
    return t


def segment_chord(routine, size, a, b):
    """Length of the segment a → b (geom frame, (3,) each) inside a convex primitive: the
    `routine`'s entry distance from a point beyond the primitive on either side of the line
    (its bounding radius ≤ 2‖size‖), so the entry and the exit both come from MuJoCo's own
    root and face choices; 0 when the line misses or the chord lies outside the segment."""
    d = [b[k] - a[k] for k in range(3)]
    dd = jnp.maximum(_dot(d, d), _MINVAL)
    centre = -_dot(a, d) / dd                              # the line's closest approach
    reach = 2.0 * jnp.sqrt(_dot(size, size) / dd) + 1e-3   # beyond the primitive, in units of d
    lo, hi = centre - reach, centre + reach
    t_in = lo + routine(size, [a[k] + lo * d[k] for k in range(3)], d)
    t_out = hi - routine(size, [a[k] + hi * d[k] for k in range(3)], [-x for x in d])
    inside = jnp.minimum(t_out, 1.0) - jnp.maximum(t_in, 0.0)
    return jnp.where(jnp.isfinite(t_in) & (inside > 0), inside, 0.0) * jnp.sqrt(dd)


def slot_chords(scene: Scene, a: jax.Array, b: jax.Array) -> jax.Array:
    """(M,) length (m) of slot m's segment a[m] → b[m] (world, (M, 3) each) inside slot m's
    primitive (`segment_chord`), 0 for inactive slots; grouped by the static slot layout
    where known (`_ray_scene_image`), else every routine runs for every slot (`ray_geom`)."""
    def chord(routine, size, pos, rot, active, a, b):
        a_g = to_frame(rot, [a[k] - pos[k] for k in range(3)])
        b_g = to_frame(rot, [b[k] - pos[k] for k in range(3)])
        return jnp.where(active, segment_chord(routine, size, a_g, b_g), 0.0)

    geoms = (scene.size, scene.pos, scene.rot, scene.active, a, b)
    if scene.slot_types is None:
        return jax.vmap(lambda t, *g: chord(lambda *r: ray_geom(t, *r), *g))(
            scene.geom_type, *geoms)
    types = np.asarray(scene.slot_types)
    out = jnp.zeros(types.shape[0])
    for geom_type, routine in RAY_ROUTINES.items():
        idx = np.flatnonzero(types == geom_type)
        if idx.size:
            out = out.at[idx].set(jax.vmap(lambda *g, r=routine: chord(r, *g))(
                *[x[idx] for x in geoms]))
    return out


def to_frame(rot, v):
    """Rᵀv by components, for a world-from-frame rotation `rot` (3, 3) and a vector given as its
    three world components (each a scalar or an array, broadcast): elementwise, so it fuses with
    what uses it, where a dot over a 3-axis runs as a loop of its own."""
    return [_dot(rot[:, k], v) for k in range(3)]


def _in_geom_frame(rot, pos, origin, rays):
    """A ray bundle from world into a geom's frame: o' = Rᵀ(o − p), d' = Rᵀd, by components
    (`rays` is the world direction (dx, dy, dz), each component of any shape)."""
    return to_frame(rot, [origin[k] - pos[k] for k in range(3)]), to_frame(rot, rays)


def ray_scene(scene: Scene, origin: jax.Array, direction: jax.Array) -> jax.Array:
    """Parameter t of the nearest hit of origin + t·direction (t >= 0) in the scene, or +inf."""
    return _ray_scene_image(scene, origin, [direction[k] for k in range(3)])


def _ray_scene_image(scene: Scene, origin: jax.Array, rays) -> jax.Array:
    """`ray_scene` for a bundle of rays from one origin, `rays` = (dx, dy, dz) by components.

    With static `scene.slot_types` the slots are grouped by type and each group is a scan that
    runs only its own routine, a fused elementwise loop over the rays per slot (as `mjx.ray`
    groups geoms by type at trace time, and as MuJoCo Warp's renderer compiles in only the
    types present; unrolling every slot instead was 15x slower on a CPU). Without, one scan
    over the slots runs `ray_geom` (every type). Either keeps a running minimum.
    """
    table = jnp.concatenate([scene.table_half, jnp.zeros(1)])
    t = jnp.where(scene.table_active, ray_plane(table, origin, rays), _INF)

    def slot(t_min, geom, routine):
        size, pos, rot, active = geom
        o, d = _in_geom_frame(rot, pos, origin, rays)
        return jnp.minimum(t_min, jnp.where(active, routine(size, o, d), _INF))

    geoms = (scene.size, scene.pos, scene.rot, scene.active)
    if scene.slot_types is not None:  # static structure: each type's slots with its routine
        types = np.asarray(scene.slot_types)
        for geom_type, routine in RAY_ROUTINES.items():
            idx = np.flatnonzero(types == geom_type)
            if idx.size:
                t, _ = jax.lax.scan(lambda t_min, g: (slot(t_min, g, routine), None), t,
                                    [x[idx] for x in geoms])
        return t

    def generic(t_min, typed):
        geom_type, *geom = typed
        return slot(t_min, geom, lambda *a: ray_geom(geom_type, *a)), None

    t, _ = jax.lax.scan(generic, t, (scene.geom_type, *geoms))
    return t


def add_depth_noise(key: jax.Array, depth: jax.Array, noise_coeff: float,
                    dropout: float) -> jax.Array:
    """Gaussian noise of σ = noise_coeff · z² on valid pixels, then dropout to 0 w.p. `dropout`.

    Pixels that read 0 (no return) stay 0; noise never makes a valid pixel negative.
    """
    k_noise, k_drop = jax.random.split(key)
    valid = depth > 0
    noisy = depth + noise_coeff * depth**2 * jax.random.normal(k_noise, depth.shape, depth.dtype)
    keep = ~jax.random.bernoulli(k_drop, dropout, depth.shape)
    return jnp.where(valid & keep, jnp.maximum(noisy, 0.0), 0.0)


def render_depth(scene: Scene, cam_pos: jax.Array, cam_rot: jax.Array, intrinsics: Intrinsics,
                 max_range: float = 2.0, key: jax.Array | None = None, noise_coeff: float = 0.0,
                 dropout: float = 0.0) -> jax.Array:
    """Z-depth image (H, W) in metres of `scene` seen by a camera at `cam_pos`, `cam_rot`.

    Args:
      scene: the primitives and table.
      cam_pos: (3,) optical centre in world.
      cam_rot: (3, 3) world-from-optical rotation (columns: optical x right, y down, z forward).
      intrinsics: static pinhole intrinsics; any resolution.
      max_range: z-depths beyond this read 0, as do rays that hit nothing.
      key: if given, `add_depth_noise(key, ., noise_coeff, dropout)` is applied.

    Because each ray has unit optical-z component, the ray parameter of the hit is its z-depth.
    """
    chex.assert_shape([cam_pos], (3,))
    chex.assert_shape([cam_rot], (3, 3))
    a, b = _pixel_ray_xy(intrinsics)
    rays = [cam_rot[k, 0] * a + cam_rot[k, 1] * b + cam_rot[k, 2] for k in range(3)]  # world
    t = _ray_scene_image(scene, cam_pos, rays)
    hit = jnp.isfinite(t) & (t <= max_range)
    depth = jnp.where(hit, t, 0.0).reshape(intrinsics.height, intrinsics.width)
    if key is not None:  # static: whether the caller asked for sensor noise
        depth = add_depth_noise(key, depth, noise_coeff, dropout)
    return depth


def deproject(depth: jax.Array, intrinsics: Intrinsics, cam_pos: jax.Array,
              cam_rot: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World points of a z-depth image: p = cam_pos + R · (z · ((u-cx)/fx, (v-cy)/fy, 1)).

    Returns points (H*W, 3), row-major over (v, u), and valid (H*W,) = finite depth > 0;
    invalid pixels give the point 0 (finite), flagged by `valid`.
    """
    chex.assert_shape([depth], (intrinsics.height, intrinsics.width))
    z = depth.reshape(-1)
    valid = jnp.isfinite(z) & (z > 0)
    z = jnp.where(valid, z, 0.0)
    a, b = _pixel_ray_xy(intrinsics)
    points = cam_pos + (jnp.stack([a, b, jnp.ones_like(a)], -1) * z[:, None]) @ cam_rot.T
    return jnp.where(valid[:, None], points, 0.0), valid


def look_at(cam_pos, target, up=(0.0, 1.0, 0.0)) -> jax.Array:
    """World-from-optical rotation of a camera at `cam_pos` looking at `target`.

    Optical z points at the target, optical y (image down) is -`up` made orthogonal to z, and
    x = y × z (right-handed). `up` must not be parallel to the viewing direction.
    """
    z = jnp.asarray(target, jnp.float32) - jnp.asarray(cam_pos, jnp.float32)
    z = z / jnp.linalg.norm(z)
    up = jnp.asarray(up, jnp.float32)
    y = -(up - jnp.dot(up, z) * z)
    y = y / jnp.maximum(jnp.linalg.norm(y), 1e-12)
    x = jnp.cross(y, z)
    return jnp.stack([x, y, z], axis=1)


def top_down_rotation(yaw: jax.Array | float = 0.0) -> jax.Array:
    """World-from-optical rotation of a camera looking straight down (optical z = -world z).

    At yaw 0 the image's x (right) is world +x and its y (down) is world -y; yaw turns about z.
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x = jnp.array([c, s, 0.0])
    y = jnp.array([s, -c, 0.0])
    z = jnp.array([0.0, 0.0, -1.0])
    return jnp.stack([x, y, z], axis=1)
