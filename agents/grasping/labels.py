"""Simulated GG-CNN training data: top-down depth crops of our scenes with grasp labels from the
known primitive geometry, and the rectangle metric that scores predicted grasps.

Labels follow GG-CNN's (Morrison et al. 2018, §IV-A): a grasp is a rectangle whose length is
the gripper opening along the closing direction; quality is 1 on its middle third, and the
angle and width maps carry its angle and opening there. Our grasps come from the geometry, one
family per graspable object, antipodal for a parallel jaw:
  box: across its shorter horizontal side, centred anywhere along the longer one;
  capsule / cylinder: across the diameter, anywhere along the axis (lying), or at any angle
    about the axis (standing within `max_tilt_deg` of vertical);
  sphere: across the diameter at any angle;
  other primitives (ellipsoids, which the object library does not use): none.
An object is graspable when its opening fits `agents.grasping.planner.grasp_reach` (the stroke
plus the grip compliance that `envs.retrieval.held_object` allows, so that labels and the
held-item rule agree) and a box lies within `max_tilt_deg` of flat; only pixels that see the
object itself are labelled (occluded parts are not). Where any angle works the angle maps get
no loss weight.

Augmentation is done by the camera, exactly: rotation is the camera's yaw, zoom its height
(scaled about `grasp.view_height`), and the crop centre is the tag plus an estimate error.

Offers `render_crop` and `render_crops` (a `CropSet`, joined by `concat_crops`),
`grasp_labels` (with `render_with_slots` and `object_grasps`), and the metric `grasp_correct`
(`grasp_rectangle`, `polygon_iou`, `angle_difference`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from agents.grasping.planner import (
    grasp_camera_pose,
    grasp_intrinsics,
    grasp_reach,
    image_angle,
    top_down_view,
)
from rfusion_jax.camera import add_depth_noise, deproject, render_depth
from rfusion_jax.config import Config
from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_CYLINDER,
    GEOM_SPHERE,
    Intrinsics,
    Scene,
    pytree_dataclass,
)


@pytree_dataclass
class ObjectGrasps:
    """Each slot's grasp family (M slots)."""

    closing: jax.Array     # (M, 3) unit horizontal closing direction (any for any_angle)
    along: jax.Array       # (M, 3) unit direction grasp centres slide along
    half_across: jax.Array  # (M,) m: half the opening the object needs
    half_along: jax.Array  # (M,) m: grasp centres lie within this of the centre along `along`
    any_angle: jax.Array   # (M,) bool: every closing direction works
    graspable: jax.Array   # (M,) bool


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def object_grasps(scene: Scene, max_tilt_deg: float, opening: float) -> ObjectGrasps:
    """The antipodal grasp family of every slot from its primitive's geometry; objects that need
    more than `opening` (m) get none."""
    axes = jnp.swapaxes(scene.rot, -1, -2)                 # (M, 3 axes, 3 world)
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    horizontal = jnp.array([1.0, 1.0, 0.0])
    # Box: the most vertical axis is "up"; close across the shorter of the other two.
    up = jnp.argmax(jnp.abs(axes[..., 2]), axis=-1)
    h1, h2 = (up + 1) % 3, (up + 2) % 3
    e1 = jnp.take_along_axis(scene.size, h1[:, None], 1)[:, 0]
    e2 = jnp.take_along_axis(scene.size, h2[:, None], 1)[:, 0]
    short, long_ = jnp.where(e1 <= e2, h1, h2), jnp.where(e1 <= e2, h2, h1)
    pick = lambda i: jnp.take_along_axis(axes, i[:, None, None], 1)[:, 0]  # noqa: E731
    box_flat = jnp.abs(jnp.take_along_axis(axes[..., 2], up[:, None], 1)[:, 0]) >= cos_tilt
    # Capsule / cylinder: close perpendicular to the axis, horizontally.
    axis = axes[:, 2]
    standing = jnp.abs(axis[:, 2]) >= cos_tilt
    across_axis = jnp.cross(jnp.array([0.0, 0.0, 1.0]), axis)
    is_box = scene.geom_type == GEOM_BOX
    is_round = (scene.geom_type == GEOM_CAPSULE) | (scene.geom_type == GEOM_CYLINDER)
    is_sphere = scene.geom_type == GEOM_SPHERE
    closing = jnp.where(is_box[:, None], pick(short) * horizontal, across_axis)
    any_angle = is_sphere | (is_round & standing)
    closing = jnp.where(any_angle[:, None], jnp.array([1.0, 0.0, 0.0]), _unit(closing))
    along = jnp.where(is_box[:, None], pick(long_), axis)
    half_across = jnp.where(is_box, jnp.minimum(e1, e2), scene.size[:, 0])
    half_along = jnp.where(is_box, jnp.maximum(e1, e2),
                           jnp.where(any_angle, 0.0, scene.size[:, 1]))
    supported = is_sphere | is_round | (is_box & box_flat)
    graspable = scene.active & supported & (2 * half_across <= opening)
    return ObjectGrasps(closing=closing, along=along, half_across=half_across,
                        half_along=half_along, any_angle=any_angle, graspable=graspable)


def nearest_slots(scene: Scene, centre: jax.Array, k: int) -> Scene:
    """The scene reduced to its `k` active slots nearest `centre` in x-y (all if it has no
    more): a crop sees a small part of the table, and a smaller scene renders faster."""
    if scene.geom_type.shape[0] <= k:
        return scene
    dist = jnp.where(scene.active, jnp.linalg.norm(scene.pos[:, :2] - centre[:2], axis=-1),
                     jnp.inf)
    idx = jnp.argsort(dist)[:k]
    return scene.replace(geom_type=scene.geom_type[idx], size=scene.size[idx],
                         pos=scene.pos[idx], rot=scene.rot[idx], active=scene.active[idx])


def render_with_slots(scene: Scene, cam_pos: jax.Array, cam_rot: jax.Array,
                      intrinsics: Intrinsics, max_range: float) -> tuple[jax.Array, jax.Array]:
    """`render_depth` of the scene, and the slot each pixel sees ((H*W,) int32, -1 for the table
    or nothing): every slot and the table are rendered alone, and the nearest return wins (the
    same minimum `render_depth` takes over slots).

    Args:
      scene: the `Scene` (M slots) to render.
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      intrinsics: the camera's intrinsics (H = height, W = width; `grasp_intrinsics` for crops).
      max_range: farthest depth returned (m, config camera.max_range).

    Returns:
      (depth, slot): (H, W) noise-free z-depth (m, 0 where nothing is hit) and (H*W,) int32.
    """
    def alone(slot):
        return render_depth(Scene(*(x[None] for x in slot), table_active=jnp.asarray(False),
                                  table_half=scene.table_half),
                            cam_pos, cam_rot, intrinsics, max_range)

    each = jax.lax.map(alone, (scene.geom_type, scene.size, scene.pos, scene.rot,
                               scene.active))                         # (M, H, W), 0 = none
    table = render_depth(scene.replace(active=jnp.zeros(1, bool), geom_type=scene.geom_type[:1],
                                       size=scene.size[:1], pos=scene.pos[:1],
                                       rot=scene.rot[:1]), cam_pos, cam_rot, intrinsics,
                         max_range)
    far = jnp.where(each > 0, each, jnp.inf)
    nearest = jnp.min(far, axis=0)
    on_object = jnp.isfinite(nearest) & ((table <= 0) | (nearest <= table))
    depth = jnp.where(on_object, nearest, table)
    slot = jnp.where(on_object, jnp.argmin(far, axis=0), -1)
    return depth, slot.reshape(-1).astype(jnp.int32)


def grasp_labels(scene: Scene, depth: jax.Array, slot: jax.Array, intrinsics: Intrinsics,
                 cam_pos: jax.Array, cam_rot: jax.Array, cfg: Config) -> tuple[dict, dict]:
    """GG-CNN label maps of a noise-free top-down `depth` whose pixels see `slot`
    (`render_with_slots`), and each slot's ground-truth grasp for the rectangle metric.

    Maps (H, W): "quality" (1 on the middle third of a grasp), "cos", "sin" (of 2θ there, else
    0), "width" (opening px / max_width_px, clipped to [0, 1]) and "angle_weight" (0 where any
    angle works). Ground truth per slot: "present" (graspable with a labelled pixel), "seg"
    (2, 2) pixel ends (u, v) of the grasp centres' segment at the surface seen, "angle",
    "opening_px", "any_angle".

    Args:
      scene: the `Scene` (M slots) the image was rendered from.
      depth: (H, W) noise-free z-depth (m), 0 where invalid.
      slot: (H*W,) int32 slot each pixel sees, -1 for the table or nothing.
      intrinsics: the crop camera's intrinsics.
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      cfg: the whole config (grasp_train.max_tilt_deg, grasp.max_width_px, `grasp_reach`).

    Returns:
      (maps, truth): dicts of (H, W) float32 maps and of (M, ...) per-slot ground truth
      ("seg" (M, 2, 2) px, "angle" (M,) rad in the image, "opening_px" (M,) px).
    """
    g = object_grasps(scene, cfg.grasp_train.max_tilt_deg, grasp_reach(cfg))
    points, valid = deproject(depth, intrinsics, cam_pos, cam_rot)
    j = jnp.maximum(slot, 0)
    offset = points - scene.pos[j]
    across = jnp.abs(jnp.sum(offset * g.closing[j], -1))
    along = jnp.abs(jnp.sum(offset * g.along[j], -1))
    radial = jnp.linalg.norm(offset[:, :2], axis=-1)
    third = g.half_across[j] / 3                                    # the middle third
    inside = jnp.where(g.any_angle[j], radial <= third, (across <= third) &
                       (along <= g.half_along[j]))
    positive = (slot >= 0) & valid & g.graspable[j] & inside
    theta = image_angle(cam_rot, g.closing[j])
    z = jnp.where(valid, depth.reshape(-1), 1.0)
    width = jnp.clip(2 * g.half_across[j] * intrinsics.fx / z / cfg.grasp.max_width_px, 0, 1)
    shape = depth.shape
    maps = {"quality": positive.astype(jnp.float32).reshape(shape),
            "cos": jnp.where(positive, jnp.cos(2 * theta), 0.0).reshape(shape),
            "sin": jnp.where(positive, jnp.sin(2 * theta), 0.0).reshape(shape),
            "width": jnp.where(positive, width, 0.0).reshape(shape),
            "angle_weight": (~(positive & g.any_angle[j])).astype(jnp.float32).reshape(shape)}

    # Ground truth: the segment of grasp centres, at the mean height of its labelled pixels.
    m = scene.pos.shape[0]
    member = positive[None, :] & (slot[None, :] == jnp.arange(m)[:, None])   # (M, P)
    count = member.sum(1)
    top = jnp.sum(jnp.where(member, points[None, :, 2], 0.0), 1) / jnp.maximum(count, 1)
    centre = scene.pos.at[:, 2].set(top)
    ends = centre[:, None] + jnp.array([-1.0, 1.0])[None, :, None] * (
        g.half_along[:, None, None] * g.along[:, None] * jnp.array([1.0, 1.0, 0.0]))
    cam = (ends - cam_pos) @ cam_rot                                         # (M, 2, 3)
    cz = jnp.maximum(cam[..., 2], 1e-6)
    seg = jnp.stack([intrinsics.fx * cam[..., 0] / cz + intrinsics.cx,
                     intrinsics.fy * cam[..., 1] / cz + intrinsics.cy], -1)
    depth_c = jnp.maximum(((centre - cam_pos) @ cam_rot)[:, 2], 1e-6)
    truth = {"present": g.graspable & (count > 0), "seg": seg,
             "angle": image_angle(cam_rot, g.closing),
             "opening_px": 2 * g.half_across * intrinsics.fx / depth_c,
             "any_angle": g.any_angle}
    return maps, truth


# --- Crops ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CropSet:
    """Rendered crops (numpy, leading axis N): noisy depth, label maps, ground truth, views."""

    depth: np.ndarray      # (N, H, W) float32, the network's input (noise, dropout)
    maps: dict             # name -> (N, H, W) label maps (see `grasp_labels`)
    truth: dict            # name -> (N, M, ...) ground-truth grasps per slot
    estimate: np.ndarray   # (N, 3) crop centre: the tag plus the estimate error
    cam_pos: np.ndarray    # (N, 3)
    cam_rot: np.ndarray    # (N, 3, 3)

    def __len__(self) -> int:
        return int(self.depth.shape[0])


def render_crop(key: jax.Array, scene: Scene, tag: jax.Array, cfg: Config, augment: bool):
    """One crop above `tag`: with `augment`, an estimate error of σ = estimate_noise, a camera
    yaw uniform in [0, 2π) (grasp_train.rotate) and a height scaled by U(zoom_min, zoom_max);
    without, exactly the grasping view `grasp_camera_pose(cfg, tag)`. Depth noise either way.
    The scene is reduced to its `crop_slots` objects nearest the crop centre first; image and
    labels both come from the reduced scene. Returns (depth, maps, truth, estimate, cam_pos,
    cam_rot).

    Args:
      key: PRNG key of the augmentation and the depth noise.
      scene: the `Scene` the crop sees.
      tag: (3,) the tag's position (m, world), the crop centre before the estimate error.
      cfg: the whole config (grasp_train augmentation and noise, grasp view, camera.max_range).
      augment: static; apply the augmentations (training crops) or not (validation crops).

    Returns:
      depth (S, S) noisy z-depth (m, S = grasp.crop_size), maps and truth (`grasp_labels`),
      estimate (3,) the crop centre (m), cam_pos (3,) and cam_rot (3, 3).
    """
    t = cfg.grasp_train
    k_err, k_yaw, k_zoom, k_noise = jax.random.split(key, 4)
    if augment:
        estimate = tag + t.estimate_noise * jax.random.normal(k_err, (3,))
        yaw = jax.random.uniform(k_yaw, (), maxval=2 * jnp.pi) if t.rotate else 0.0
        zoom = jax.random.uniform(k_zoom, (), minval=t.zoom_min, maxval=t.zoom_max)
        cam_pos, cam_rot = top_down_view(estimate, cfg.grasp.view_height * zoom, yaw)
    else:
        estimate = tag
        cam_pos, cam_rot = grasp_camera_pose(cfg, estimate)
    intr = grasp_intrinsics(cfg)
    scene = nearest_slots(scene, estimate, t.crop_slots)
    clean, slot = render_with_slots(scene, cam_pos, cam_rot, intr, cfg.camera.max_range)
    depth = add_depth_noise(k_noise, clean, t.depth_noise, t.dropout)
    maps, truth = grasp_labels(scene, clean, slot, intr, cam_pos, cam_rot, cfg)
    return depth, maps, truth, estimate, cam_pos, cam_rot


@functools.partial(jax.jit, static_argnames=("cfg", "augment"))
def _render_chunk(keys: jax.Array, tasks, cfg: Config, augment: bool):
    """`render_crop` of each (key, task) in turn: one compilation per chunk shape and config."""
    return jax.lax.map(lambda a: render_crop(a[0], a[1].scene, a[1].tag, cfg, augment),
                       (keys, tasks))


def render_crops(key: jax.Array, tasks, cfg: Config, augment: bool, chunk: int = 128,
                 progress=None) -> CropSet:
    """`render_crop` for every task of a batched `envs.search.Task` (its scene and tag), in
    jitted chunks of `chunk` (compiled once per chunk shape and config); key i is
    fold_in(key, i).

    Args:
      key: PRNG key; crop i uses fold_in(key, i).
      tasks: a batched `envs.search.Task` with leading axis N.
      cfg: the whole config (`render_crop`).
      augment: apply the training augmentations (`render_crop`).
      chunk: crops per jitted call (the last chunk is padded; at most N).
      progress: called as progress(done, N) after every chunk, or None.

    Returns:
      A `CropSet` of N crops (numpy).
    """
    n = int(tasks.tag.shape[0])
    chunk = min(chunk, n)
    parts = []
    for start in range(0, n, chunk):
        idx = np.minimum(np.arange(start, start + chunk), n - 1)  # pad the last chunk
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(idx))
        out = jax.device_get(_render_chunk(keys, jax.tree.map(lambda x: x[idx], tasks), cfg,
                                           augment))
        parts.append(jax.tree.map(lambda x: x[: min(chunk, n - start)], out))
        if progress is not None:
            progress(min(start + chunk, n), n)
    depth, maps, truth, estimate, cam_pos, cam_rot = jax.tree.map(
        lambda *xs: np.concatenate(xs), *parts)
    return CropSet(depth, maps, truth, estimate, cam_pos, cam_rot)


def concat_crops(*sets: CropSet) -> CropSet:
    """The crops of `sets` in order, as one `CropSet`; ground truth of fewer slots is padded
    with absent ones (a scene of fewer slots than `grasp_train.crop_slots` keeps them all)."""
    slots = max(s.truth["present"].shape[1] for s in sets)

    def pad(x):
        return np.pad(x, [(0, 0), (0, slots - x.shape[1])] + [(0, 0)] * (x.ndim - 2))

    return CropSet(depth=np.concatenate([s.depth for s in sets]),
                   maps={k: np.concatenate([s.maps[k] for s in sets]) for k in sets[0].maps},
                   truth={k: np.concatenate([pad(s.truth[k]) for s in sets])
                          for k in sets[0].truth},
                   estimate=np.concatenate([s.estimate for s in sets]),
                   cam_pos=np.concatenate([s.cam_pos for s in sets]),
                   cam_rot=np.concatenate([s.cam_rot for s in sets]))


# --- The rectangle metric (Jiang et al. 2011; GG-CNN §V) -------------------------------------

def grasp_rectangle(centre, angle: float, length: float, jaw: float) -> np.ndarray:
    """(4, 2) corners (u, v), counter-clockwise in (u, v), of a grasp rectangle: `length` along
    the closing direction (cos θ, sin θ), `jaw` across it."""
    c, s = math.cos(angle), math.sin(angle)
    a, b = np.array([c, s]) * length / 2, np.array([-s, c]) * jaw / 2
    return np.asarray(centre, np.float64) + np.stack([-a - b, a - b, a + b, -a + b])


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: `subject` clipped to the convex, counter-clockwise `clipper`."""
    out = subject
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        if len(out) == 0:
            break
        side = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])  # noqa: E731,B023
        pts, nxt = [], np.roll(out, -1, axis=0)
        for p, q in zip(out, nxt):
            sp, sq = side(p), side(q)
            if sp >= 0:
                pts.append(p)
            if sp * sq < 0:
                pts.append(p + (q - p) * sp / (sp - sq))
        out = np.array(pts).reshape(-1, 2)
    return out


def polygon_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two convex polygons (k, 2), exactly."""
    inter = _area(_clip(a, b))
    union = _area(a) + _area(b) - inter
    return inter / union if union > 0 else 0.0


def angle_difference(a: float, b: float) -> float:
    """|a - b| for grasp angles, which repeat every π: in [0, π/2]."""
    d = (a - b) % math.pi
    return min(d, math.pi - d)


def grasp_correct(u: float, v: float, angle: float, opening_px: float, truth: dict,
                  min_iou: float = 0.25, max_angle_deg: float = 30.0) -> bool:
    """The rectangle criterion: the predicted grasp (centre (u, v), image angle, opening) is
    correct when, for some present ground-truth object, it is within `max_angle_deg` of the
    object's angle and its rectangle has IoU > `min_iou` with the object's nearest grasp.
    Rectangles are as long as the opening and half as wide (GG-CNN's convention); the nearest
    grasp of a family is centred at the prediction's projection onto the family's segment, and
    an any-angle object takes the prediction's angle.

    Args:
      u: predicted grasp centre, image column (px).
      v: predicted grasp centre, image row (px).
      angle: predicted closing direction in the image (rad).
      opening_px: predicted opening (px).
      truth: one crop's ground truth (`grasp_labels`), numpy arrays.
      min_iou: IoU the rectangles must exceed.
      max_angle_deg: largest angle difference (deg).

    Returns:
      True when the grasp is correct.
    """
    pred = grasp_rectangle((u, v), angle, opening_px, opening_px / 2)
    for m in np.flatnonzero(truth["present"]):
        a, b = truth["seg"][m]
        ab = b - a
        t = np.clip(np.dot(np.array([u, v]) - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
        gt_angle = angle if truth["any_angle"][m] else float(truth["angle"][m])
        if angle_difference(angle, gt_angle) > math.radians(max_angle_deg):
            continue
        length = float(truth["opening_px"][m])
        if polygon_iou(pred, grasp_rectangle(a + t * ab, gt_angle, length, length / 2)) > min_iou:
            return True
    return False
