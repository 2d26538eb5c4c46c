"""RF-visual grasping (§5, §6.3): GG-CNN on a top-down crop above the RF estimate, the RF
attention mask, and the best grasp inside it as a world gripper pose.

After localization the gripper moves above the estimate in x-y (§5); the wrist camera looks
straight down from `env.pregrasp_height` above it (`grasp_camera_pose`). Its depth crop, the
central square of the D415 view (`grasp.crop_fov_deg`) at `grasp.crop_size` px, goes through
GG-CNN; a circular binary mask of radius 5 cm about the estimate (§6.3), or one adapted to the
target's size (§5 fn. 10), selects which pixels may be grasped; the highest-quality pixel inside
it becomes a `GraspPose` for a Robotiq 2F-85 (85 mm stroke). Everything is written for one image
and is pure: callers jit and vmap.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from agents.ggcnn import GGCNN, post_process, select_peak
from rfusion_jax.camera import deproject, top_down_rotation
from rfusion_jax.config import Config
from rfusion_jax.types import GraspPose, Intrinsics


def grasp_intrinsics(cfg: Config) -> Intrinsics:
    """Intrinsics of the square grasp crop: `crop_size` px over `crop_fov_deg` both ways."""
    g = cfg.grasp
    return Intrinsics.from_fov(g.crop_size, g.crop_size, g.crop_fov_deg, g.crop_fov_deg)


def top_down_view(target: jax.Array, height: jax.Array | float, yaw: jax.Array | float = 0.0):
    """(cam_pos, cam_rot) of a camera looking straight down at `target` from `height` above it,
    turned by `yaw` about z (camera.top_down_rotation)."""
    chex.assert_shape([target], (3,))
    return (target + jnp.array([0.0, 0.0, 1.0]) * height,
            top_down_rotation(jnp.asarray(yaw, jnp.float32)))


def grasp_camera_pose(cfg: Config, estimate: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The grasping view (§5): the camera `env.pregrasp_height` straight above the estimate,
    image x along world x. The wrist sits at cam_pos - wrist.camera_offset."""
    return top_down_view(estimate, cfg.env.pregrasp_height)


def attention_radius(cfg: Config, object_extent: jax.Array | float | None = None):
    """The RF attention mask's radius (m): `grasp.attention_radius` (5 cm, §6.3), or with
    `grasp.attention_from_size` max(that, attention_size_scale x the target's longest extent)
    (§5 fn. 10: the mask adapts to the target's dimensions, known from its tag's ID)."""
    g = cfg.grasp
    if not g.attention_from_size:
        return g.attention_radius
    if object_extent is None:
        raise ValueError("grasp.attention_from_size is set: pass the target's longest extent "
                         "(object_extent, m)")
    return jnp.maximum(g.attention_radius, g.attention_size_scale * object_extent)


def attention_mask(intrinsics: Intrinsics, cam_pos: jax.Array, cam_rot: jax.Array,
                   depth: jax.Array, estimate: jax.Array, radius) -> jax.Array:
    """(H, W) bool: pixels with a depth return whose surface point lies within `radius` of the
    RF estimate in x-y (§5: a circular binary mask centred at the item's location). The circle
    is horizontal, so a target under a pile selects what lies on top of it (decluttering)."""
    chex.assert_shape([estimate], (3,))
    points, valid = deproject(depth, intrinsics, cam_pos, cam_rot)
    near = jnp.sum((points[:, :2] - estimate[:2]) ** 2, axis=-1) <= radius ** 2
    return (valid & near).reshape(depth.shape)


def image_angle(cam_rot: jax.Array, direction: jax.Array) -> jax.Array:
    """Image angle θ ((du, dv) = (cos θ, sin θ)) of world directions (..., 3) seen by a
    top-down camera: the optical-frame direction Rᵀd."""
    d = direction @ cam_rot
    return jnp.arctan2(d[..., 1], d[..., 0])


def image_angle_to_yaw(cam_rot: jax.Array, theta: jax.Array) -> jax.Array:
    """World yaw of the closing direction at image angle θ (a top-down camera)."""
    d = cam_rot @ jnp.stack([jnp.cos(theta), jnp.sin(theta), jnp.zeros_like(theta)])
    return jnp.arctan2(d[1], d[0])


def grasp_at_pixel(cfg: Config, intrinsics: Intrinsics, maps: dict[str, jax.Array],
                   index: jax.Array, found: jax.Array, depth: jax.Array, cam_pos: jax.Array,
                   cam_rot: jax.Array, fallback: jax.Array) -> GraspPose:
    """The world grasp of pixel `index` (flat) of post-processed maps.

    Centre: the pixel's surface point lowered by `grasp.grasp_depth`, but by at most half its
    height above the table. Yaw: the map's angle turned into the world. Width: the map's
    opening in pixels (width x max_width_px) at the pixel's depth, plus `width_margin`, capped
    at the stroke. Invalid (nothing found, or no depth there): centre `fallback`, yaw 0, the
    full stroke, quality 0, valid False; never NaN.
    """
    g = cfg.grasp
    points, has_depth = deproject(depth, intrinsics, cam_pos, cam_rot)
    z = jnp.where(has_depth[index], depth.reshape(-1)[index], 0.0)
    point = points[index]
    centre = point - jnp.array([0.0, 0.0, 1.0]) * jnp.minimum(
        g.grasp_depth, jnp.maximum(point[2], 0.0) / 2)
    opening = maps["width"].reshape(-1)[index] * g.max_width_px * z / intrinsics.fx
    ok = found & has_depth[index]
    return GraspPose(
        centre=jnp.where(ok, centre, fallback),
        yaw=jnp.where(ok, image_angle_to_yaw(cam_rot, maps["angle"].reshape(-1)[index]), 0.0),
        width=jnp.where(ok, jnp.minimum(opening + g.width_margin, g.stroke), g.stroke),
        quality=jnp.where(ok, maps["quality"].reshape(-1)[index], 0.0),
        valid=ok)


def plan_grasp(network: GGCNN, params, cfg: Config, depth: jax.Array, cam_pos: jax.Array,
               cam_rot: jax.Array, estimate: jax.Array,
               object_extent: jax.Array | float | None = None) -> GraspPose:
    """The best grasp inside the RF attention mask (§5, Fig. 6).

    Args:
      network, params: GG-CNN (agents/ggcnn.py `load_ggcnn`).
      cfg: the config (static): grasp crop, smoothing, mask, gripper.
      depth: (crop_size, crop_size) z-depth (m) from `cam_pos`, `cam_rot` with
        `grasp_intrinsics(cfg)`; 0 where there is no return.
      cam_pos, cam_rot: the camera pose (usually `grasp_camera_pose(cfg, estimate)`).
      estimate: (3,) the RF location estimate.
      object_extent: the target's longest extent (m), used when grasp.attention_from_size.

    Returns a `GraspPose`; valid=False (and no NaN) when no pixel in the mask has depth.
    """
    intr = grasp_intrinsics(cfg)
    chex.assert_shape([depth], (intr.height, intr.width))
    chex.assert_shape([cam_pos, estimate], (3,))
    maps = network.apply(params, depth[None, :, :, None])
    maps = post_process({k: v[0] for k, v in maps.items()}, cfg.grasp.sigma)
    mask = attention_mask(intr, cam_pos, cam_rot, depth, estimate,
                          attention_radius(cfg, object_extent))
    index, found = select_peak(maps["quality"], mask)
    return grasp_at_pixel(cfg, intr, maps, index, found, depth, cam_pos, cam_rot, estimate)
