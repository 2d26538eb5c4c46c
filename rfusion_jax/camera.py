"""Wrist depth camera: analytic ray casting of primitive scenes, and deprojection (§3 Step 2).

`render_depth` intersects every pixel ray with every scene slot (inactive slots read +inf) and
the table plane and keeps the nearest hit. Each primitive follows MuJoCo's own ray routines
(`mj_ray`, engine_ray.c) face for face, so that MuJoCo's C ray caster is the test reference:
planes are one-sided (hit from their +z side only) and a ray counts hits at parameter t >= 0.
Written for one image; callers vmap (or `lax.map`) over scenes and cameras.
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

    A numpy constant (intrinsics are static), so it folds into the compiled program.
    """
    v, u = np.meshgrid(np.arange(intrinsics.height), np.arange(intrinsics.width), indexing="ij")
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones_like(u, dtype=np.float64)], axis=-1)
    return rays.reshape(-1, 3).astype(np.float32)


# --- Ray-primitive intersection, one ray (o, d) in the geom's own frame; d need not be unit. ---
# Each returns the smallest t >= 0 with o + t d on the surface, or +inf.

def _first(ts: jax.Array, ok: jax.Array) -> jax.Array:
    """min over the candidate parameters that are accepted and non-negative, else +inf."""
    return jnp.min(jnp.where(ok & (ts >= 0), ts, _INF))


def _quadratic(a, b, c):
    """Both roots of a t² + 2 b t + c = 0 and whether they exist (MuJoCo's ray_quad)."""
    det = b * b - a * c
    ok = (det >= _MINVAL) & (a > _MINVAL)
    sq = jnp.sqrt(jnp.where(ok, det, 1.0))
    a_safe = jnp.where(ok, a, 1.0)
    return jnp.stack([(-b - sq) / a_safe, (-b + sq) / a_safe]), ok


def _ray_quad_choice(t, ok):
    """MuJoCo's ray_quad answer: the smaller root if >= 0, else the larger, else none."""
    return jnp.where(~ok, -1.0, jnp.where(t[0] >= 0, t[0], t[1]))


def ray_plane(size, o, d):
    """One-sided plane z = 0, hit only from z > 0; bounded by |x| <= size[0], |y| <= size[1]
    where those are > 0."""
    toward = d[2] < -_MINVAL
    t = -o[2] / jnp.where(toward, d[2], -1.0)
    p = o + t * d
    inside = ((size[0] <= 0) | (jnp.abs(p[0]) <= size[0])) & \
             ((size[1] <= 0) | (jnp.abs(p[1]) <= size[1]))
    return _first(t[None], (toward & inside)[None])


def ray_sphere(size, o, d):
    """Sphere of radius size[0] at the origin."""
    t, ok = _quadratic(d @ d, o @ d, o @ o - size[0] ** 2)
    return _first(_ray_quad_choice(t, ok)[None], ok[None])


def ray_ellipsoid(size, o, d):
    """Ellipsoid with semi-axes size (x/a)² + (y/b)² + (z/c)² = 1."""
    s = 1.0 / size**2
    t, ok = _quadratic(jnp.sum(s * d * d), jnp.sum(s * d * o), jnp.sum(s * o * o) - 1.0)
    return _first(_ray_quad_choice(t, ok)[None], ok[None])


def _round_side(size, o, d):
    """The side x² + y² = r² between z = ±h: MuJoCo's choice of root, then the height check."""
    t, ok = _quadratic(d[0] ** 2 + d[1] ** 2, d[0] * o[0] + d[1] * o[1],
                       o[0] ** 2 + o[1] ** 2 - size[0] ** 2)
    t_side = _ray_quad_choice(t, ok)
    return t_side, ok & (jnp.abs(o[2] + t_side * d[2]) <= size[1])


def ray_capsule(size, o, d):
    """Capsule of radius size[0] and half-length size[1] along z: side plus two half-spheres."""
    t_side, ok_side = _round_side(size, o, d)
    ts, oks = [t_side[None]], [ok_side[None]]
    for sign in (1.0, -1.0):
        oc = o - jnp.array([0.0, 0.0, sign * size[1]])
        t, ok = _quadratic(d @ d, d @ oc, oc @ oc - size[0] ** 2)
        on_cap = sign * (o[2] + t * d[2]) >= size[1]  # the half beyond the side
        ts.append(t)
        oks.append(ok & on_cap)
    return _first(jnp.concatenate(ts), jnp.concatenate(oks))


def ray_cylinder(size, o, d):
    """Cylinder of radius size[0] and half-height size[1] along z: flat faces plus side."""
    t_side, ok_side = _round_side(size, o, d)
    axial = jnp.abs(d[2]) > _MINVAL
    dz = jnp.where(axial, d[2], 1.0)
    t_cap = (jnp.array([-1.0, 1.0]) * size[1] - o[2]) / dz
    px, py = o[0] + t_cap * d[0], o[1] + t_cap * d[1]
    ok_cap = axial & (px**2 + py**2 <= size[0] ** 2)
    return _first(jnp.concatenate([t_side[None], t_cap]),
                  jnp.concatenate([ok_side[None], ok_cap]))


def ray_box(size, o, d):
    """Box of half-extents size: each of the six faces, accepted inside its rectangle."""
    axial = jnp.abs(d) > _MINVAL                                        # (3,)
    d_safe = jnp.where(axial, d, 1.0)
    t = (jnp.array([[-1.0], [1.0]]) * size - o) / d_safe                # (2 sides, 3 axes)
    p = o + t[..., None] * d                                            # (2, 3 faces, 3 coords)
    within = jnp.abs(p) <= size                                         # (2, 3, 3)
    other = ~jnp.eye(3, dtype=bool)                                     # coords off the face axis
    ok = axial & jnp.all(within | ~other, axis=-1)                      # (2, 3)
    return _first(t.reshape(-1), ok.reshape(-1))


def ray_geom(geom_type, size, o, d):
    """Ray parameter of the first hit with a primitive of MuJoCo type `geom_type`, or +inf."""
    ts = jnp.stack([ray_plane(size, o, d), ray_sphere(size, o, d), ray_capsule(size, o, d),
                    ray_ellipsoid(size, o, d), ray_cylinder(size, o, d), ray_box(size, o, d)])
    codes = jnp.array([GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER,
                       GEOM_BOX])
    return jnp.min(jnp.where(codes == geom_type, ts, _INF))


def ray_scene(scene: Scene, origin: jax.Array, direction: jax.Array) -> jax.Array:
    """Parameter t of the nearest hit of origin + t·direction (t >= 0) in the scene, or +inf."""
    return _ray_scene_image(scene, origin, direction[None])[0]


def _ray_scene_image(scene: Scene, origin: jax.Array, rays: jax.Array) -> jax.Array:
    """`ray_scene` for every ray of an image (P, 3) from one origin, as a loop over slots.

    Keeping a running minimum slot by slot, rather than the (P, slots) table of every hit,
    keeps the working set at one image: 1.4x faster on a CPU and far less memory traffic.
    """
    t_table = jax.vmap(ray_plane, (None, None, 0))(
        jnp.concatenate([scene.table_half, jnp.zeros(1)]), origin, rays)

    def slot(t_min, geom):
        geom_type, size, pos, rot, active = geom
        t = jax.vmap(ray_geom, (None, None, None, 0))(geom_type, size, rot.T @ (origin - pos),
                                                      rays @ rot)   # local o = Rᵀ(o - p), d = Rᵀd
        return jnp.minimum(t_min, jnp.where(active, t, _INF)), None

    t, _ = jax.lax.scan(slot, jnp.where(scene.table_active, t_table, _INF),
                        (scene.geom_type, scene.size, scene.pos, scene.rot, scene.active))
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
    rays = jnp.asarray(pixel_rays(intrinsics)) @ cam_rot.T                   # (P, 3) world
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
    points = cam_pos + (jnp.asarray(pixel_rays(intrinsics)) * z[:, None]) @ cam_rot.T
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
