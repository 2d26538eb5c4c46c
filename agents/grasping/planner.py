"""RF-visual grasping (§5, §6.3): GG-CNN on a top-down crop above the RF estimate, the RF
attention mask, and the best grasp inside it as a world gripper pose.

After localization the gripper moves above the estimate in x-y (§5); the wrist camera looks
straight down from `grasp.view_height` above it (`grasp_camera_pose`). Its depth crop, the
central square of the D415 view (`grasp.crop_fov_deg`) at `grasp.crop_size` px, goes through
GG-CNN; a circular binary mask of radius 5 cm about the estimate (§6.3), or one adapted to the
target's size (§5 fn. 10), selects which pixels may be grasped; the highest-quality pixel inside
it becomes a `GraspPose` for a Robotiq 2F-85 (85 mm stroke). Everything is written for one image
and is pure: callers jit and vmap.

`plan_grasp` is the whole step; its parts are `attention_mask` (`attention_radius`),
`peaks`, `grasp_at_pixel`, `refine_grasp` (`closing_chord`, `across_angle`, `near_shortest`,
`fits`), `near_avoided` and `highest_between_fingertips`, with the view `grasp_camera_pose` and
`grasp_intrinsics`.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from agents.grasping.ggcnn import GGCNN, post_process, select_peak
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
    """The grasping view (§5): the camera `grasp.view_height` straight above the estimate,
    image x along world x. The wrist sits at cam_pos - wrist.camera_offset."""
    return top_down_view(estimate, cfg.grasp.view_height)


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
                   depth: jax.Array, estimate: jax.Array, radius,
                   min_height: float = 0.0) -> jax.Array:
    """(H, W) bool: pixels with a depth return whose surface point lies within `radius` of the
    RF estimate in x-y (§5: a circular binary mask centred at the item's location) and at least
    `min_height` above the table (z = 0: the table itself is never grasped). The circle is
    horizontal, so a target under a pile selects what lies on top of it (decluttering).

    Args:
      intrinsics: the crop camera's intrinsics (`grasp_intrinsics`).
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      depth: (H, W) z-depth (m), 0 where there is no return.
      estimate: (3,) the RF location estimate (m, world).
      radius: the mask's radius in x-y (m, `attention_radius`).
      min_height: lowest selectable surface height (m, config grasp.min_surface_height).

    Returns:
      (H, W) bool.
    """
    chex.assert_shape([estimate], (3,))
    points, valid = deproject(depth, intrinsics, cam_pos, cam_rot)
    near = jnp.sum((points[:, :2] - estimate[:2]) ** 2, axis=-1) <= radius ** 2
    return (valid & near & (points[:, 2] >= min_height)).reshape(depth.shape)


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

    Args:
      cfg: the whole config (grasp.grasp_depth, max_width_px, width_margin, stroke).
      intrinsics: the crop camera's intrinsics.
      maps: `ggcnn.post_process` output, (H, W) "quality", "angle" (rad) and "width".
      index: () int flat pixel index into H*W (`select_peak`).
      found: () bool, whether a pixel was selected.
      depth: (H, W) z-depth (m), 0 where there is no return.
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      fallback: (3,) centre of an invalid grasp (m), usually the estimate.

    Returns:
      A `GraspPose` (centre (3,) m, yaw rad, width m, quality, valid).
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


def grasp_reach(cfg: Config) -> float:
    """The widest item the open fingertips clear (m): `grasp.stroke` plus
    `retrieval.grip_compliance`, as `envs.retrieval.held_object` holds items and as the GG-CNN
    labels count them graspable (`agents.grasping.labels.object_grasps`)."""
    return cfg.grasp.stroke + cfg.retrieval.grip_compliance


def fits(chord, spacing, clearance: float):
    """Whether an item `chord` (m) across the closing line fits between open fingertips
    `spacing` (m) apart (the opening plus the grip compliance, `held_object`'s; at most
    `grasp_reach`) with at least `clearance` (m) of slack: the planner's one test of a grasp
    the gripper can hold."""
    return chord + clearance <= spacing


def project_to_pixels(intrinsics: Intrinsics, cam_pos: jax.Array, cam_rot: jax.Array,
                      points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The nearest pixel (flat index, row-major) of world points (N, 3) and whether it lies in
    the image in front of the camera (the pinhole of `deproject`, inverted); index 0 if not."""
    cam = (points - cam_pos) @ cam_rot                                # optical frame
    front = cam[:, 2] > 1e-6
    zc = jnp.where(front, cam[:, 2], 1.0)
    u = jnp.round(intrinsics.fx * cam[:, 0] / zc + intrinsics.cx)
    v = jnp.round(intrinsics.fy * cam[:, 1] / zc + intrinsics.cy)
    inside = front & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    index = jnp.where(inside, v * intrinsics.width + u, 0.0).astype(jnp.int32)
    return index, inside


class Chord(NamedTuple):
    """The top item along one closing line through the grasp pixel (`closing_chord`);
    positions are metres along the line from the pixel's surface point."""

    mid: jax.Array       # the chord's midpoint (0 unless ok)
    length: jax.Array    # the chord's length (0 unless bounded)
    bounded: jax.Array   # both ends lie in the crop
    ok: jax.Array        # bounded, and the grasp centred on it clears and holds it
    edge_l: jax.Array    # the left end (<= 0), meaningful where stop_l
    edge_r: jax.Array    # the right end (>= 0), meaningful where stop_r
    stop_l: jax.Array    # the left end lies in the crop
    stop_r: jax.Array    # the right end lies in the crop
    hedge: jax.Array     # the one-sided grasp's centre (0 unless hedge_ok)
    hedge_ok: jax.Array  # one end lies in the crop, the item runs off it at the other


def closing_chord(points: jax.Array, has_depth: jax.Array, index: jax.Array,
                  seen: jax.Array, offsets: jax.Array, direction: jax.Array,
                  surface: jax.Array, close_z: jax.Array, width_for, compliance: float,
                  reach: float, clearance: float) -> Chord:
    """The chord of the top item along one closing line, from the depth crop.

    The line runs through `surface` (the grasp pixel's surface point) along `direction`
    (3,), sampled at `offsets` (S,) m (S odd, 0 in the middle), each sample seen at pixel
    `index` (S,) (in the crop where `seen`). A sample is *above* when its pixel has a return
    whose surface lies above the closing height `close_z`, and *below* when it has one that
    does not; a pixel without a return (depth 0) is neither and never ends the run. The chord
    is the contiguous run of samples about the pixel that are not below; each end lies halfway
    between the run's outermost surface point and the first sample below (taken where its
    own surface point is, when that is nearer: the side face of a box seen below the closing
    height). It is *bounded* when both first samples below lie in the crop.

    The grasp centred on the chord opens `width_for(chord)`; it is ok when the chord fits the
    open fingertips (the opening plus `compliance` apart, as `held_object` has them, `fits`:
    at least `clearance` of slack) and nothing else seen above the closing height lies between
    them and it (beyond the crop, unseen, it may: the fingertips' descent there is a risk the
    robot takes).

    When one end lies in the crop and the run goes on to the crop's edge at the other (an
    item wider than the view: a cover close under the camera), the *hedge* opens the full
    `reach` with the fingertip `clearance` beyond the seen end: it holds the item whenever
    its chord fits the reach (`fits`), and the run seen must.

    Args:
      points: (H*W, 3) the crop's deprojected surface points (m, world; `deproject`).
      has_depth: (H*W,) bool, pixels with a return.
      index: (S,) int32 flat pixel of each sample (`project_to_pixels`).
      seen: (S,) bool, the sample projects into the crop.
      offsets: (S,) sample positions along the line (m), S odd, 0 in the middle.
      direction: (3,) unit closing direction (horizontal).
      surface: (3,) the grasp pixel's surface point (m, world).
      close_z: () closing height (m, world z), the grasp centre's.
      width_for: chord length (m) -> opening (m) of the grasp centred on it.
      compliance: extra fingertip spacing (m, config retrieval.grip_compliance).
      reach: full opening of a hedge (m, `grasp_reach`).
      clearance: slack the open fingertips leave about a chord (m, config grasp.clearance),
        all beyond the seen end for a hedge.

    Returns:
      A `Chord` of () fields (positions in m along the line from `surface`).
    """
    count = offsets.shape[0]
    k = jnp.arange(count)
    centre = count // 2
    z = points[index, 2]
    known = seen & has_depth[index]
    above = known & (z > close_z)
    stop = ~seen | (known & ~above)                      # below the closing height, or off the crop
    along = (points[index] - surface) @ direction        # where each sample's surface point is
    right = jnp.min(jnp.where(stop & (k > centre), k, count))
    left = jnp.max(jnp.where(stop & (k < centre), k, -1))
    r, lft = jnp.minimum(right, count - 1), jnp.maximum(left, 0)
    stop_r, stop_l = (right < count) & seen[r], (left >= 0) & seen[lft]
    open_r, open_l = (right < count) & ~seen[r], (left >= 0) & ~seen[lft]
    bounded = stop_r & stop_l
    run = above & (k > left) & (k < right)
    # The run's outermost surface points; the pixel's own point is in it by construction.
    inner_r = jnp.maximum(jnp.max(jnp.where(run, along, -jnp.inf)), 0.0)
    inner_l = jnp.minimum(jnp.min(jnp.where(run, along, jnp.inf)), 0.0)
    outer_r = jnp.clip(jnp.where(known[r], along[r], offsets[r]), inner_r, offsets[r])
    outer_l = jnp.clip(jnp.where(known[lft], along[lft], offsets[lft]), offsets[lft], inner_l)
    edge_r, edge_l = (inner_r + outer_r) / 2, (inner_l + outer_l) / 2
    chord, mid = edge_r - edge_l, (edge_r + edge_l) / 2

    def clear(lo, hi):  # nothing seen above the closing height on [lo, hi] beyond the run
        return ~jnp.any((offsets >= lo) & (offsets <= hi) & ((k <= left) | (k >= right)) &
                        above)

    tips = (width_for(chord) + compliance) / 2                     # open fingertips about mid
    ok = bounded & clear(mid - tips, mid + tips) & fits(chord, 2 * tips, clearance)
    hedge_r = stop_r & open_l & clear(edge_r, edge_r + clearance) & fits(
        edge_r - offsets[lft], reach, clearance)
    hedge_l = stop_l & open_r & clear(edge_l - clearance, edge_l) & fits(
        offsets[r] - edge_l, reach, clearance)
    hedge = jnp.where(hedge_r, edge_r + clearance - reach / 2, edge_l - clearance + reach / 2)
    hedge_ok = hedge_r | hedge_l
    return Chord(mid=jnp.where(ok, mid, 0.0), length=jnp.where(bounded, chord, 0.0),
                 bounded=bounded, ok=ok, edge_l=edge_l, edge_r=edge_r, stop_l=stop_l,
                 stop_r=stop_r, hedge=jnp.where(hedge_ok, hedge, 0.0), hedge_ok=hedge_ok)


def across_angle(angles: jax.Array, chords: jax.Array, bounded: jax.Array):
    """The closing angle across a strip from chords through one point at several angles:
    between parallel edges w apart, chord(φ) = w / cos(φ - φ0), so 1/chord = a cos φ +
    b sin φ with φ0 = atan2(b, a); least squares over the bounded chords. Returns (φ0, fit):
    fit is False (φ0 = 0) with fewer than three bounded chords or a singular system."""
    w = bounded.astype(jnp.float32)
    basis = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1) * w[:, None]   # (K, 2)
    target = jnp.where(bounded, 1.0 / jnp.where(bounded, chords, 1.0), 0.0)
    m, rhs = basis.T @ basis, basis.T @ target
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    fit = (jnp.sum(w) >= 3) & (det > 1e-6)
    safe = jnp.where(fit, det, 1.0)
    a = (m[1, 1] * rhs[0] - m[0, 1] * rhs[1]) / safe
    b = (m[0, 0] * rhs[1] - m[1, 0] * rhs[0]) / safe
    fit = fit & (a > 0)
    return jnp.where(fit, jnp.arctan2(b, jnp.where(fit, a, 1.0)), 0.0), fit


# The strip fits of `refine_grasp` use the lines within this of the shortest one: those cross a
# cover's two long sides (through its middle, every line within atan(length / width) >= 59° of
# across does, for the 10-25 cm covers), where lines along it would end on its short ends.
FIT_HALF_WIDTH = jnp.pi / 6  # 30° (a float: no device array at import)


def near_shortest(angles: jax.Array, lengths: jax.Array, ok: jax.Array):
    """The angles (K,) of closing lines as seen from the shortest `ok` one, folded into
    (-π/2, π/2] about it (a line at φ + π is the line at φ), and which `ok` lines lie within
    `FIT_HALF_WIDTH` of it: the inputs of a strip fit (`across_angle`)."""
    shortest = angles[jnp.argmin(jnp.where(ok, lengths, jnp.inf))]
    rel = jnp.pi / 2 - jnp.mod(jnp.pi / 2 - (angles - shortest), jnp.pi)
    return shortest + rel, ok & (jnp.abs(rel) <= FIT_HALF_WIDTH)


def refine_grasp(cfg: Config, intrinsics: Intrinsics, grasp: GraspPose, index: jax.Array,
                 depth: jax.Array, cam_pos: jax.Array, cam_rot: jax.Array) -> GraspPose:
    """GG-CNN's grasp refined on the depth crop (`refined`, without saying if it hedged)."""
    return refined(cfg, intrinsics, grasp, index, depth, cam_pos, cam_rot)[0]


def refined(cfg: Config, intrinsics: Intrinsics, grasp: GraspPose, index: jax.Array,
            depth: jax.Array, cam_pos: jax.Array, cam_rot: jax.Array
            ) -> tuple[GraspPose, jax.Array]:
    """GG-CNN's grasp refined on the depth crop, as grasp pipelines do after the network's
    peak (§5: GG-CNN [44] picks the pixel; its quality label is 1 on the middle third of the
    grasp and its angle is coarse, so a cover wider than the stroke falls out of reach).

    Along the closing lines through pixel `index` at the closing angles
    `grasp.refine_angle_step_deg` x (-n..n) about GG-CNN's (n = `grasp.refine_angles`), the
    top item's chord at the grasp's closing height (`closing_chord`: `grasp.refine_samples`
    samples over the reach `grasp_reach` either side). The chords within `FIT_HALF_WIDTH` of
    the shortest give the across direction (`near_shortest`, `across_angle`); its chord, when
    ok, is taken (one estimate from several chords, steadier than the shortest of them, which
    pixel steps blur); else the shortest ok chord among the candidates. The grasp is centred on
    the chord's midpoint (at GG-CNN's height) and opens chord + `grasp.width_margin`, up to the
    stroke.

    With no ok chord and `grasp.refine_one_sided`, an item that runs off the crop on one side
    (a cover close under the camera) is grasped across its seen edge: the edge's normal from
    the edge's distances along the candidate lines near the shortest (`across_angle` again:
    d(φ) = h / cos(φ - φ0)); along it, the chord if both ends show and it is ok, else the full
    stroke with the near fingertip `grasp.clearance` beyond the edge (`Chord.hedge`).
    Otherwise, or when the grasp is invalid, it is returned unchanged and invalid. A chord is
    ok, and a hedge taken, only when it fits the open fingertips with `grasp.clearance` to
    spare (`fits`: the paperback, 14.0 cm across, fits the 14.5 cm reach only with at most
    5 mm).

    Args:
      cfg: the whole config (static; grasp.refine_*, width_margin, stroke,
        retrieval.grip_compliance).
      intrinsics: the crop camera's intrinsics.
      grasp: GG-CNN's `GraspPose` at the pixel (`grasp_at_pixel`).
      index: () int flat index of that pixel into H*W.
      depth: (H, W) z-depth (m), 0 where there is no return.
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.

    Returns:
      (grasp, hedged): the `GraspPose` refined where a chord or a hedge was taken, else
      `grasp` itself but invalid (GG-CNN's own opening held nothing at 776 such pixels of the
      five failed episodes of issue 21, s191219 banks, the verified grasps 89%); and () bool
      whether it hedges (a bet on the side the crop does not show).
    """
    g = cfg.grasp
    chord_at, surface = _chords(cfg, intrinsics, grasp, index, depth, cam_pos, cam_rot)
    width_for = _width_for(cfg)
    turn = jnp.deg2rad(g.refine_angle_step_deg) * jnp.arange(-g.refine_angles,
                                                               g.refine_angles + 1)
    ch = jax.vmap(chord_at)(grasp.yaw + turn)
    angles, near = near_shortest(turn, ch.length, ch.bounded)
    across, fit = across_angle(angles, ch.length, near)
    fitted = chord_at(grasp.yaw + across)
    shortest = jnp.argmin(jnp.where(ch.ok, ch.length, jnp.inf))
    use_fit = fit & fitted.ok
    two_sided = use_fit | jnp.any(ch.ok)
    yaw = grasp.yaw + jnp.where(use_fit, across, turn[shortest])
    mid = jnp.where(use_fit, fitted.mid, ch.mid[shortest])
    width = width_for(jnp.where(use_fit, fitted.length, ch.length[shortest]))
    if g.refine_one_sided:  # static: the config says whether to hedge
        side_r = jnp.sum(ch.stop_r) >= jnp.sum(ch.stop_l)
        dist = jnp.where(side_r, ch.edge_r, -ch.edge_l)
        angles, near = near_shortest(turn, dist, jnp.where(side_r, ch.stop_r, ch.stop_l) &
                                     (dist > 0))
        normal, fit_e = across_angle(angles, dist, near)
        hedged = chord_at(grasp.yaw + normal)     # across the seen edge: both ends may show
        chord = ~two_sided & fit_e & hedged.ok
        hedge = ~two_sided & fit_e & ~hedged.ok & hedged.hedge_ok
        yaw = jnp.where(chord | hedge, grasp.yaw + normal, yaw)
        mid = jnp.where(chord, hedged.mid, jnp.where(hedge, hedged.hedge, mid))
        width = jnp.where(chord, width_for(hedged.length), jnp.where(hedge, g.stroke, width))
        two_sided = two_sided | chord | hedge
    centre = (surface + mid * jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0])).at[2].set(
        grasp.centre[2])
    use = grasp.valid & two_sided
    hedged = use & hedge if g.refine_one_sided else jnp.zeros((), bool)
    return grasp.replace(centre=jnp.where(use, centre, grasp.centre),
                         yaw=jnp.where(use, jnp.arctan2(jnp.sin(yaw), jnp.cos(yaw)), grasp.yaw),
                         width=jnp.where(use, width, grasp.width), valid=use), hedged


def _width_for(cfg: Config):
    """Chord (m) -> opening (m) of the grasp centred on it: chord + width_margin, up to the
    stroke."""
    return lambda chord: jnp.minimum(chord + cfg.grasp.width_margin, cfg.grasp.stroke)


def _chords(cfg: Config, intrinsics: Intrinsics, grasp: GraspPose, index: jax.Array,
            depth: jax.Array, cam_pos: jax.Array, cam_rot: jax.Array):
    """(chord_at, surface): chord_at(yaw) is the top item's `Chord` along the closing line at
    world `yaw` through pixel `index`'s surface point `surface` (3,), at `grasp`'s closing
    height (`closing_chord`, `grasp.refine_samples` samples over `grasp_reach` either side)."""
    g = cfg.grasp
    chex.assert_shape([depth], (intrinsics.height, intrinsics.width))
    points, has_depth = deproject(depth, intrinsics, cam_pos, cam_rot)
    surface = points[index]
    reach = grasp_reach(cfg)
    offsets = jnp.linspace(-reach, reach, g.refine_samples + 1 - g.refine_samples % 2)

    def chord_at(yaw):
        direction = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
        line = surface + offsets[:, None] * direction
        pixel, seen = project_to_pixels(intrinsics, cam_pos, cam_rot, line)
        return closing_chord(points, has_depth, pixel, seen, offsets, direction, surface,
                             grasp.centre[2], _width_for(cfg), cfg.retrieval.grip_compliance,
                             reach, g.clearance)
    return chord_at, surface


def near_avoided(intrinsics: Intrinsics, cam_pos: jax.Array, cam_rot: jax.Array,
                 depth: jax.Array, centres: jax.Array, valid: jax.Array, radius) -> jax.Array:
    """(H, W) bool: pixels with a depth return whose surface point lies less than `radius`
    from one of the `valid` (K,) grasp `centres` (K, 3) in x-y (a vertical cylinder about
    each, as `attention_mask` draws its circle).

    Args:
      intrinsics: the crop camera's intrinsics.
      cam_pos: (3,) camera position (m, world).
      cam_rot: (3, 3) world-from-optical rotation.
      depth: (H, W) z-depth (m), 0 where there is no return.
      centres: (K, 3) centres of grasps that lifted nothing (m, world).
      valid: (K,) bool, the slots of `centres` that hold one.
      radius: exclusion radius in x-y (m, config grasp.retry_exclusion_radius).

    Returns:
      (H, W) bool, True for the pixels to avoid.
    """
    chex.assert_rank(centres, 2)
    chex.assert_shape([centres], (valid.shape[0], 3))
    points, has_depth = deproject(depth, intrinsics, cam_pos, cam_rot)
    return (has_depth & _near_any(points[:, :2], centres, valid, radius)).reshape(depth.shape)


def _near_any(xy: jax.Array, centres: jax.Array, valid: jax.Array, radius) -> jax.Array:
    """(...) bool: each point xy (..., 2) lies less than `radius` from one of the `valid` (K,)
    `centres` (K, 3) in x-y."""
    d2 = jnp.sum((xy[..., None, :] - centres[:, :2]) ** 2, axis=-1)             # (..., K)
    return jnp.any(valid & (d2 < radius ** 2), axis=-1)


def highest_between_fingertips(cfg: Config, intrinsics: Intrinsics, grasp: GraspPose,
                               points: jax.Array, has_depth: jax.Array, cam_pos: jax.Array,
                               cam_rot: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(index, height): the crop pixel (flat) of the highest surface seen on `grasp`'s closing
    line between its open fingertips, the opening plus `retrieval.grip_compliance` apart (as
    `envs.retrieval.held_object` closes them, `grasp.refine_samples` samples), and that
    surface's height (m, world z; -inf and index 0 where no sample has a return). Descending,
    the fingers meet this surface first (§5: remove what is on top of the target). `points`,
    `has_depth`: the crop deprojected (`deproject`), once per plan.
    """
    half = (jnp.minimum(grasp.width, cfg.grasp.stroke) + cfg.retrieval.grip_compliance) / 2
    along = jnp.linspace(-1.0, 1.0, cfg.grasp.refine_samples) * half
    direction = jnp.stack([jnp.cos(grasp.yaw), jnp.sin(grasp.yaw), jnp.zeros_like(grasp.yaw)])
    pixel, seen = project_to_pixels(intrinsics, cam_pos, cam_rot,
                                    grasp.centre + along[:, None] * direction)
    z = jnp.where(seen & has_depth[pixel], points[pixel, 2], -jnp.inf)
    top = jnp.argmax(z)
    return pixel[top], z[top]


def peaks(quality: jax.Array, mask: jax.Array, points: jax.Array, count: int,
          radius) -> tuple[jax.Array, jax.Array]:
    """The `count` best peaks of the quality map among `mask`ed pixels, best first, each at
    least `radius` in x-y from the surface points of the ones before (greedy non-maximum
    suppression): (flat indices (count,), found (count,) bool; index 0 where not found).

    Args:
      quality: (H, W) GG-CNN's post-processed quality.
      mask: (H, W) bool, the selectable pixels.
      points: (H*W, 3) the crop's deprojected surface points (m, world; `deproject`).
      count: how many peaks (static).
      radius: suppression radius in x-y (m); 0 may repeat a peak.
    """
    xy = points[:, :2]

    def step(free, _):
        index, found = select_peak(quality, free)
        near = jnp.sum((xy - xy[index]) ** 2, axis=-1) < radius ** 2
        return free & ~(found & near.reshape(free.shape)), (index, found)
    _, out = jax.lax.scan(step, mask, None, length=count)
    return out


def plan_grasp(network: GGCNN, params, cfg: Config, depth: jax.Array, cam_pos: jax.Array,
               cam_rot: jax.Array, estimate: jax.Array,
               object_extent: jax.Array | float | None = None,
               avoid: tuple[jax.Array, jax.Array] | None = None) -> GraspPose:
    """The best grasp inside the RF attention mask (§5, Fig. 6) that the gripper can be seen to
    hold, away from grasps that failed.

    Args:
      network, params: GG-CNN (agents/grasping/ggcnn.py `load_ggcnn`).
      cfg: the config (static): grasp crop, smoothing, mask, gripper.
      depth: (crop_size, crop_size) z-depth (m) from `cam_pos`, `cam_rot` with
        `grasp_intrinsics(cfg)`; 0 where there is no return.
      cam_pos, cam_rot: the camera pose (usually `grasp_camera_pose(cfg, estimate)`).
      estimate: (3,) the RF location estimate.
      object_extent: the target's longest extent (m), used when grasp.attention_from_size.
      avoid: (centres (K, 3), valid (K,) bool), the centres of grasps that just lifted
        nothing (fixed K; invalid slots are ignored). Pixels within
        `grasp.retry_exclusion_radius` of a valid one in x-y are not selectable; if that
        leaves none in the mask, the grasp is the one without `avoid` (a repeat beats giving
        up: an invalid grasp would cost the attempt all the same). A refined grasp that the
        refinement carries back within the radius (it centres on the item's chord, whichever
        of its pixels was picked) is not taken. None, or no valid slot, gives the grasp
        without `avoid`.

    With `grasp.refine`, the candidates are GG-CNN's best 1 + `grasp.wide_replans` peaks in
    the mask (outside `avoid`'s exclusion), each `grasp.retry_exclusion_radius` from the
    better ones (`peaks`), all refined (`refined`); the grasp is the best one whose hold the
    refinement verified: a chord that fits the open fingertips, else a hedge (on s191219's
    nlos_two_piles scene 44, two-sided grasps held the paperback at 300 of 300 pixels, hedges
    at 397 of 473). A grasp it could not verify (an item too wide to hold, or one whose chord
    runs into its neighbours at the closing height) is never returned; with none verified,
    the best comes back invalid (a new localization round follows, `envs.retrieval`).
    Without `grasp.refine` the grasp is GG-CNN's at its best peak.

    A grasp under something higher is re-planned on top of it, up to `grasp.climbs` times: when
    the highest surface seen between the open fingertips (`highest_between_fingertips`) lies
    more than `grasp.climb_height` above the closing height, the descending fingers would stop
    on it (an item resting on the one grasped, which never reaches down to the closing height:
    `envs.retrieval.held_object` holds nothing), so a grasp on that surface (GG-CNN's
    maps there, refined) replaces it when it is valid: GG-CNN's peak among the pixels within
    `grasp.attention_radius` of that surface in x-y and no more than `grasp.climb_height` below
    it (the attention mask moved onto what is on top; they may lie outside the first mask) and
    outside `avoid`'s exclusion, unless its refined centre returns into it.

    Last, the fingers close `grasp.grasp_depth` below the highest surface seen between the
    open fingertips when that is higher than the closing height so far: below the top of what
    they meet first, not of the pixel (a pixel on the flank of a lying marker or screwdriver,
    3 cm across, puts the closing height under its bottom when it rests on another item).

    Returns a `GraspPose`; valid=False (and no NaN) when no pixel in the mask has depth, or
    when no candidate's hold was verified (the best candidate's centre and yaw kept).
    """
    g = cfg.grasp
    intr = grasp_intrinsics(cfg)
    chex.assert_shape([depth], (intr.height, intr.width))
    chex.assert_shape([cam_pos, estimate], (3,))
    maps = network.apply(params, depth[None, :, :, None])
    maps = post_process({k: v[0] for k, v in maps.items()}, g.sigma)
    mask = attention_mask(intr, cam_pos, cam_rot, depth, estimate,
                          attention_radius(cfg, object_extent), g.min_surface_height)
    points, has_depth = deproject(depth, intr, cam_pos, cam_rot)
    first, found = select_peak(maps["quality"], mask)

    def at_pixel(index):
        """GG-CNN's grasp at pixel `index`, refined when the config says so, and whether it
        hedges (`refined`)."""
        grasp = grasp_at_pixel(cfg, intr, maps, index, found, depth, cam_pos, cam_rot,
                               estimate)
        if g.refine:  # static: the config says whether to refine
            return refined(cfg, intr, grasp, index, depth, cam_pos, cam_rot)
        return grasp, jnp.zeros((), bool)

    def returns(grasp):
        """Whether the grasp's centre lies within the exclusion radius of a failed one."""
        if avoid is None:  # static
            return jnp.zeros((), bool)
        return _near_any(grasp.centre[:2], centres, valid, g.retry_exclusion_radius)

    excluded = jnp.zeros(mask.shape, bool)
    if avoid is not None:  # static: whether the caller keeps failed grasps
        centres, valid = avoid
        excluded = near_avoided(intr, cam_pos, cam_rot, depth, centres, valid,
                                g.retry_exclusion_radius)
    _, elsewhere = select_peak(maps["quality"], mask & ~excluded)
    index, seen = peaks(maps["quality"], mask & ~(excluded & elsewhere), points,
                        1 + (g.wide_replans if g.refine else 0), g.retry_exclusion_radius)
    index = jnp.where(seen, index, first)
    grasps, hedged = jax.vmap(at_pixel)(index)
    ok = seen & grasps.valid & ~(elsewhere & jax.vmap(returns)(grasps))
    best = jnp.argmax(jnp.where(ok, 2 - hedged, 0))   # two-sided, else a hedge, else the first
    grasp = jax.tree.map(lambda x: x[best], grasps).replace(valid=ok[best])
    for _ in range(g.climbs):  # static
        index, top = highest_between_fingertips(cfg, intr, grasp, points, has_depth, cam_pos,
                                                cam_rot)
        on = attention_mask(intr, cam_pos, cam_rot, depth, points[index], g.attention_radius,
                            top - g.climb_height)
        peak, seen = select_peak(maps["quality"], on & ~excluded)
        on_top = at_pixel(peak)[0]
        under = grasp.valid & (top > grasp.centre[2] + g.climb_height) & seen & on_top.valid
        under = under & ~returns(on_top)
        grasp = jax.tree.map(lambda a, b: jnp.where(under, a, b), on_top, grasp)
    _, top = highest_between_fingertips(cfg, intr, grasp, points, has_depth, cam_pos, cam_rot)
    z = jnp.where(grasp.valid, jnp.maximum(grasp.centre[2], top - g.grasp_depth),
                  grasp.centre[2])
    return grasp.replace(centre=grasp.centre.at[2].set(z))
