"""Viewers of the environments' own states: the dense RF-visual fusion of a `SearchState` (in
the spirit of the paper's Fig. 2a and Fig. 3c) and an animated top-down view of a retrieval
episode. matplotlib is imported inside the functions (Agg backend), so importing this module is
cheap.

    save_search_figure("fusion.png", env, [("RFusion", state), ("array scan", other)])

`save_episode_gif` animates a retrieval episode from frames built with `overview_depth`;
`fusion_figure` and `state_panels` are the parts of `save_search_figure`.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from envs.search import SearchEnv, SearchState, camera_pose
from rfusion_jax.camera import pixel_rays, render_depth, top_down_rotation
from rfusion_jax.cloud import voxel_centres
from rfusion_jax.fusion import cluster_labels
from rfusion_jax.types import Intrinsics, RangeReading, Scene, VoxelGrid

_CLUSTER_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def pyplot():
    """matplotlib.pyplot on the Agg backend (files, no display)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _round_trip(x, tx, rx):
    return np.linalg.norm(x - tx, axis=-1) + np.linalg.norm(x - rx, axis=-1)


def fusion_figure(depth, intrinsics: Intrinsics, cam_pos, cam_rot, grid: VoxelGrid, possible,
                  candidates, cluster_ids, tx, rx, readings: RangeReading, tag=None,
                  centres=None, centre_valid=None, delta: float = 0.035, section_y=None,
                  axes=None, stage: str = "", show_view: int = -1, estimate=None):
    """A three-panel figure: what the camera saw, the fusion in an x-z section, the top view.

    Args:
      depth: (H, W) or (K, H, W) z-depth images; the last is drawn.
      intrinsics: their intrinsics; cam_pos (3,) or (K, 3), cam_rot (3, 3) or (K, 3, 3).
      grid: the voxel grid; possible, candidates (V,) bool; cluster_ids (V,) int, -1 = none.
      tx, rx: (N, 3) antenna positions; readings: RangeReading with (N,) round_trip, valid.
      tag: optional (3,) true tag position; centres (k, 3), centre_valid (k,): cluster centres.
      delta: δ of Eq. 1-2, the half-width of each shell drawn.
      section_y: y of the x-z section (default: the tag's y, else the grid's middle).
      axes: optional three matplotlib axes to draw into (a row of a larger figure).
      stage: a prefix for the panel titles, e.g. "1 vantage point".
      show_view: which depth image (and camera) panel (a) shows.
      estimate: optional (3,) position estimate (trilateration, §4.3).

    Returns the matplotlib Figure. Surface points of every view are drawn in the section.
    """
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    depths = np.asarray(depth).reshape(-1, intrinsics.height, intrinsics.width)
    depth = depths[show_view]
    cam_pos = np.atleast_2d(np.asarray(cam_pos, np.float64))
    cam_rot = np.asarray(cam_rot, np.float64).reshape(-1, 3, 3)
    possible, candidates = np.asarray(possible, bool), np.asarray(candidates, bool)
    cluster_ids = np.asarray(cluster_ids)
    tx, rx = np.asarray(tx, np.float64), np.asarray(rx, np.float64)
    rt, valid = np.asarray(readings.round_trip, np.float64), np.asarray(readings.valid, bool)
    nx, ny, nz = grid.shape
    h = grid.resolution
    (x0, y0, z0), (x1, y1, z1) = grid.bounds
    shape3 = (nx, ny, nz)
    poss3, cand3, ids3 = possible.reshape(shape3), candidates.reshape(shape3), \
        cluster_ids.reshape(shape3)
    if section_y is None:
        section_y = float(tag[1]) if tag is not None else 0.5 * (y0 + y1)
    j = int(np.clip(np.floor((section_y - y0) / h), 0, ny - 1))

    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(17, 5.6),
                                 gridspec_kw={"width_ratios": [1.0, 1.25, 0.95]})
        fig.suptitle("Dense RF-visual geometric fusion (RFusion §3): the camera fills the pile "
                     "to the table, the RF range cuts a shell through it", fontsize=13)
    fig = axes[0].figure
    pre = f"{stage}: " if stage else ""

    # (a) the depth image
    ax = axes[0]
    shown = np.where(depth > 0, depth, np.nan)
    im = ax.imshow(shown, cmap="viridis_r", interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02, label="z-depth (m)")
    ax.set_title(f"(a) {pre}depth image of camera {show_view % len(depths) + 1} "
                 f"({depth.shape[1]}×{depth.shape[0]} px)\nnear = yellow; blank = no return",
                 fontsize=10)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")

    # (b) x-z section at y = section_y: dense cloud, shells, candidates (Fig. 3c)
    ax = axes[1]
    ext = (x0, x1, z0, z1)
    free = ~poss3[:, j, :].T
    ax.imshow(np.where(free, 1.0, np.nan), origin="lower", extent=ext, cmap="Greys",
              vmin=0, vmax=8, aspect="auto", interpolation="nearest")
    ax.imshow(np.where(poss3[:, j, :].T, 1.0, np.nan), origin="lower", extent=ext,
              cmap="Greys", vmin=0, vmax=2.2, aspect="auto", interpolation="nearest")
    rgb = np.full((nz, nx, 4), 0.0)
    for c in range(int(cluster_ids.max()) + 1 if cluster_ids.size else 0):
        sel = cand3[:, j, :].T & (ids3[:, j, :].T == c)
        rgb[sel] = plt.matplotlib.colors.to_rgba(_CLUSTER_COLOURS[c % len(_CLUSTER_COLOURS)])
    ax.imshow(rgb, origin="lower", extent=ext, aspect="auto", interpolation="nearest")
    # the observed surface: deprojected depth points near the section (Fig. 3b's black line)
    for view in range(min(len(depths), len(cam_pos))):
        z = depths[view].reshape(-1, 1)
        pts = cam_pos[view] + (pixel_rays(intrinsics) * z) @ cam_rot[view].T
        near = (z[:, 0] > 0) & (np.abs(pts[:, 1] - section_y) < 0.5 * h)
        ax.plot(pts[near, 0], pts[near, 2], "k.", ms=2.5)
    gx, gz = np.meshgrid(np.linspace(x0, x1, 300), np.linspace(z0, z1 + 0.25, 200))
    plane = np.stack([gx, np.full_like(gx, section_y), gz], -1)
    for i in np.flatnonzero(valid):
        f = _round_trip(plane, tx[i], rx[i]) - rt[i]
        ax.contourf(gx, gz, np.abs(f), levels=[0, delta], colors=["tab:cyan"], alpha=0.13)
        ax.contour(gx, gz, f, levels=[-delta, delta], colors=["tab:cyan"], linewidths=0.8)
    mids = 0.5 * (tx + rx)
    ax.plot(mids[valid, 0], mids[valid, 2], "^", color="tab:cyan", mec="k", ms=10)
    ax.plot(cam_pos[:, 0], cam_pos[:, 2], "s", color="0.3", mec="k", ms=7)
    if centres is not None:
        cv = np.ones(len(centres), bool) if centre_valid is None else np.asarray(centre_valid)
        cen = np.asarray(centres)[cv]
        ax.plot(cen[:, 0], cen[:, 2], "X", color="white", mec="k", ms=7, alpha=0.8)
    if tag is not None:
        ax.plot(tag[0], tag[2], "*", color="gold", mec="k", ms=13, alpha=0.9)
    if estimate is not None:
        ax.plot(estimate[0], estimate[2], "P", color="tab:pink", mec="k", ms=11)
    ax.axhline(0.0, color="k", lw=2.5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(-0.02, z1 + 0.25)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"(b) {pre}side section at y = {section_y:.2f} m:\n"
                 "dense cloud ∩ RF shells (Eq. 2)", fontsize=10)
    handles = [
        Patch(color="0.55", label="possible: behind the surface, above the table, or unseen "
                                  "(top view: in the column)"),
        Patch(color="0.93", label="seen free (carved)"),
        Line2D([], [], color="k", marker=".", ls="", label="observed surface points"),
        Patch(color="tab:cyan", alpha=0.35, label="RF shell |‖x−tx‖+‖x−rx‖−d| < δ"),
        Patch(color="tab:red", label="candidates (colour = k-means cluster)"),
        Line2D([], [], color="tab:cyan", marker="^", mec="k", ls="", label="antennas"),
        Line2D([], [], color="0.3", marker="s", mec="k", ls="", label="cameras"),
        Line2D([], [], color="white", marker="X", mec="k", ls="",
               label="k-means cluster centres (projected)"),
        Line2D([], [], color="gold", marker="*", mec="k", ms=12, ls="", label="true tag"),
        Line2D([], [], color="tab:pink", marker="P", mec="k", ls="", label="estimate (§4.3)"),
    ]

    # (c) top view: candidates through the whole height, clusters, antennas, tag
    ax = axes[2]
    ext = (x0, x1, y0, y1)
    column = poss3.any(axis=2).T
    ax.imshow(np.where(column, 1.0, np.nan), origin="lower", extent=ext, cmap="Greys",
              vmin=0, vmax=3, interpolation="nearest")
    rgb = np.full((ny, nx, 4), 0.0)
    top_ids = np.where(cand3, ids3, -1).max(axis=2).T
    for c in range(int(top_ids.max()) + 1):
        rgb[top_ids == c] = plt.matplotlib.colors.to_rgba(
            _CLUSTER_COLOURS[c % len(_CLUSTER_COLOURS)])
    ax.imshow(rgb, origin="lower", extent=ext, interpolation="nearest")
    ax.plot(mids[valid, 0], mids[valid, 1], "^", color="tab:cyan", mec="k", ms=10)
    for i in np.flatnonzero(valid):
        ax.plot([tx[i, 0], rx[i, 0]], [tx[i, 1], rx[i, 1]], "-", color="tab:cyan", lw=1.5)
    ax.plot(cam_pos[:, 0], cam_pos[:, 1], "s", color="0.3", mec="k", ms=7)
    if centres is not None:
        ax.plot(cen[:, 0], cen[:, 1], "X", color="white", mec="k", ms=7, alpha=0.8)
    if tag is not None:
        ax.plot(tag[0], tag[1], "*", color="gold", mec="k", ms=13, alpha=0.9)
    if estimate is not None:
        ax.plot(estimate[0], estimate[1], "P", color="tab:pink", mec="k", ms=11)
    ax.axhline(section_y, color="k", ls="--", lw=0.8)
    ax.set_xlim(x0 - 0.02, x1 + 0.02)
    ax.set_ylim(y0 - 0.02, y1 + 0.02)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    n_cand = int(candidates.sum())
    ax.set_title(f"(c) {pre}top view: {n_cand} candidate\nvoxels "
                 f"({n_cand * h**3 * 1e6:.0f} cm³); dashed line = section (b)", fontsize=10)
    fig._rfusion_legend = handles  # the caller places one legend for the whole figure
    return fig


def _finish(fig, bottom: float = 0.1):
    fig.legend(handles=fig._rfusion_legend, loc="lower center", ncol=5, fontsize=9,
               framealpha=0.95)
    fig.tight_layout(rect=(0, bottom, 1, 0.95))



def state_panels(env: SearchEnv, state: SearchState) -> dict:
    """What `fusion_figure` draws of one environment's state, as keyword arguments: its views
    (re-rendered without noise from the state's scene at its vantage points), its carved cloud,
    the candidates of Eq. 2 (`SearchEnv.candidates`) coloured by their nearest cluster centre,
    its readings and its estimate."""
    t = int(state.t)
    cam_pos, cam_rot = jax.vmap(lambda w, y: camera_pose(env.cfg, w, y))(state.wrists[:t],
                                                                           state.yaws[:t])
    depth = jax.vmap(lambda p, r: render_depth(state.task.scene, p, r, env.intrinsics,
                                               env.cfg.camera.max_range))(cam_pos, cam_rot)
    candidates = env.candidates(state)
    ids = cluster_labels(voxel_centres(env.grid), candidates, state.centres, state.centre_valid)
    panels = dict(depth=depth, cam_pos=cam_pos, cam_rot=cam_rot, possible=state.possible,
                  candidates=candidates, cluster_ids=ids, tx=state.tx[:t], rx=state.rx[:t],
                  tag=state.task.tag, centres=state.centres, centre_valid=state.centre_valid,
                  readings=RangeReading(round_trip=state.round_trip[:t],
                                        snr_db=np.zeros(t, np.float32), valid=state.valid[:t]),
                  estimate=state.estimate if bool(state.estimate_ok) else None)
    return {**jax.tree.map(np.asarray, panels), "intrinsics": env.intrinsics, "grid": env.grid,
            "delta": env.cfg.rf.delta}


def save_search_figure(path, env: SearchEnv, rows: list[tuple[str, SearchState]],
                       title: str = "") -> Path:
    """One row of `fusion_figure` per (label, state) of `env`, written as a PNG; returns the
    path."""
    plt = pyplot()
    fig, axes = plt.subplots(len(rows), 3, figsize=(17, 5.75 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.0, 1.25, 0.95]})
    if title:
        fig.suptitle(title, fontsize=12)
    for ax, (label, state) in zip(axes, rows):
        fusion_figure(axes=ax, stage=f"{label}, {int(state.t)} vantage points",
                      **state_panels(env, state))
    _finish(fig, bottom=0.12 / len(rows))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def overview_camera(height: float = 1.25, size: int = 160) -> tuple[np.ndarray, np.ndarray,
                                                                     Intrinsics]:
    """(cam_pos, cam_rot, intrinsics) of a camera straight above the workspace centre at
    `height`, image x along world x, wide enough for the 0.7 m x 1 m table."""
    return (np.array([0.0, 0.0, height], np.float32), np.asarray(top_down_rotation(0.0)),
            Intrinsics.from_fov(size, size, 45.0, 45.0))


def _pixel(p, cam_pos, intr: Intrinsics):
    """Pixel (u, v) of world points (..., 3) in the overview (top-down, yaw 0) camera."""
    p = np.asarray(p, float)
    z = cam_pos[2] - p[..., 2]
    return intr.cx + intr.fx * (p[..., 0] - cam_pos[0]) / z, \
        intr.cy - intr.fy * (p[..., 1] - cam_pos[1]) / z


def save_episode_gif(path, frames: list[dict], fps: float = 1.0) -> Path:
    """An animated GIF of a retrieval episode, one frame per step, top-down.

    Each frame: {"depth": (H, W) overview depth image, "cam_pos": the overview camera's
    position, "intrinsics", "title", and optionally "tag", "estimate" (3,), "grasp"
    (centre, yaw, width) and "wrists" (N, 3) vantage points so far}.
    """
    plt = pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig, ax = plt.subplots(figsize=(5.6, 5.6))
    fig.colorbar(ScalarMappable(Normalize(0.0, 0.3), "viridis"), ax=ax, shrink=0.8,
                 label="height above the table (m)")

    def draw(k):
        f = frames[k]
        ax.clear()
        cam_pos, intr = np.asarray(f["cam_pos"]), f["intrinsics"]
        depth = np.where(f["depth"] > 0, f["depth"], np.nan)
        ax.imshow(cam_pos[2] - depth, cmap="viridis", vmin=0.0, vmax=0.3)
        if f.get("wrists") is not None and len(f["wrists"]):
            u, v = _pixel(f["wrists"], cam_pos, intr)
            ax.plot(u, v, "w.-", lw=1, ms=6, label="vantage points")
        if f.get("tag") is not None:
            u, v = _pixel(f["tag"], cam_pos, intr)
            ax.plot(u, v, "r*", ms=12, label="tag (truth)")
        if f.get("estimate") is not None:
            u, v = _pixel(f["estimate"], cam_pos, intr)
            ax.plot(u, v, "X", ms=10, mfc="w", mec="k", label="RF estimate")
        if f.get("grasp") is not None:
            c, yaw, w = f["grasp"]
            d = 0.5 * w * np.array([np.cos(yaw), np.sin(yaw), 0.0])
            u, v = _pixel(np.stack([np.asarray(c) - d, np.asarray(c) + d]), cam_pos, intr)
            ax.plot(u, v, "m-", lw=3, label="closing line")
        ax.set_title(f["title"], fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(loc="lower center", fontsize=7, ncol=2, bbox_to_anchor=(0.5, -0.16))
        return []

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    tmp.replace(path)
    plt.close(fig)
    return path


def overview_depth(scene: Scene, height: float = 1.25, size: int = 160) -> dict:
    """The overview camera's depth image of `scene` and its pose, as a frame's fields."""
    cam_pos, cam_rot, intr = overview_camera(height, size)
    depth = np.asarray(jax.jit(render_depth, static_argnums=(3, 4))(scene, cam_pos, cam_rot,
                                                                     intr, 3.0))
    return {"depth": depth, "cam_pos": cam_pos, "intrinsics": intr}
