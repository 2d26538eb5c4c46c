"""Figures of the dense RF-visual fusion (in the spirit of the paper's Fig. 2a and Fig. 3c).

matplotlib is imported inside the functions (Agg backend), so importing this module is cheap.

    path = save_demo_figure("fusion.png")   # a synthetic pile, four vantage points
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rfusion_jax.types import Intrinsics, RangeReading, Scene, VoxelGrid

_CLUSTER_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _pyplot():
    try:
        import matplotlib
    except ImportError as e:  # pragma: no cover - matplotlib is a declared dependency
        raise ImportError("figures need matplotlib: pip install matplotlib") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _round_trip(x, tx, rx):
    return np.linalg.norm(x - tx, axis=-1) + np.linalg.norm(x - rx, axis=-1)


def fusion_figure(depth, intrinsics: Intrinsics, cam_pos, cam_rot, grid: VoxelGrid, possible,
                  candidates, cluster_ids, tx, rx, readings: RangeReading, tag=None,
                  centres=None, centre_valid=None, delta: float = 0.035, section_y=None,
                  axes=None, stage: str = "", show_view: int = -1):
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

    Returns the matplotlib Figure. Surface points of every view are drawn in the section.
    """
    plt = _pyplot()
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
    from rfusion_jax.camera import pixel_rays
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


def save_fusion_figure(path, *args, **kwargs) -> Path:
    """`fusion_figure(*args, **kwargs)` written as a PNG to `path`; returns the path."""
    plt = _pyplot()
    fig = fusion_figure(*args, **kwargs)
    _finish(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def demo_scene() -> tuple[Scene, np.ndarray]:
    """A small pile: two boxes stacked over the tagged item, a cylinder, a ball, a loose box.

    Returns the Scene and the tag position (inside the bottom box, under the pile).
    """
    from rfusion_jax.types import GEOM_BOX, GEOM_CYLINDER, GEOM_SPHERE

    def yaw(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)

    objects = [  # (type, size, pos, rot)
        (GEOM_BOX, (0.07, 0.05, 0.03), (0.05, 0.05, 0.03), yaw(0.3)),         # tagged item
        (GEOM_BOX, (0.09, 0.07, 0.025), (0.06, 0.04, 0.085), yaw(-0.2)),      # on top of it
        (GEOM_CYLINDER, (0.035, 0.06, 0), (-0.12, -0.15, 0.06), yaw(0.0)),
        (GEOM_SPHERE, (0.04, 0, 0), (0.2, -0.25, 0.04), yaw(0.0)),
        (GEOM_BOX, (0.05, 0.05, 0.04), (-0.18, 0.25, 0.04), yaw(0.7)),
        (GEOM_CYLINDER, (0.05, 0.02, 0), (0.15, 0.3, 0.02), yaw(0.0)),
    ]
    n = 8
    geom_type = np.full(n, GEOM_SPHERE, np.int32)
    size = np.full((n, 3), 0.01, np.float32)
    pos = np.zeros((n, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
    active = np.zeros(n, bool)
    for i, (t, s, p, r) in enumerate(objects):
        geom_type[i], size[i], pos[i], rot[i], active[i] = t, s, p, r, True
    scene = Scene(geom_type=geom_type, size=size, pos=pos, rot=rot, active=active,
                  table_active=np.asarray(True), table_half=np.zeros(2, np.float32))
    return scene, np.array([0.06, 0.05, 0.02], np.float32)


def save_demo_figure(path, seed: int = 0, voxel_size: float = 0.01, width: int = 160,
                     height: int = 96) -> Path:
    """Runs render → deproject → RANSAC → carve → Eq. 2 → k-means on `demo_scene` and saves a
    two-row figure: after the first vantage point (one view, one reading: Fig. 3c) and after
    four. Returns the path. Takes about ten seconds on a CPU."""
    import jax
    import jax.numpy as jnp

    from rfusion_jax.camera import deproject, look_at, render_depth
    from rfusion_jax.cloud import carve, empty_grid, fit_table_plane, voxel_centres
    from rfusion_jax.config import RFConfig
    from rfusion_jax.fusion import candidate_mask, cluster_labels, masked_kmeans
    from rfusion_jax.rf import sample_range

    plt = _pyplot()
    scene, tag = demo_scene()
    intr = Intrinsics.d415(width, height)
    grid = VoxelGrid(bounds=((-0.35, -0.5, 0.0), (0.35, 0.5, 0.3)), resolution=voxel_size)
    wrists = np.array([[-0.15, -0.1, 0.45], [0.25, -0.3, 0.4], [0.2, 0.3, 0.45],
                       [-0.25, 0.3, 0.4]], np.float32)
    cam_pos = wrists + np.array([0.0, 0.06, 0.0], np.float32)
    cam_rot = np.stack([np.asarray(look_at(p, (0.0, 0.0, 0.0))) for p in cam_pos])
    tx = wrists + np.array([0.04, 0.0, 0.0], np.float32)
    rx = wrists - np.array([0.04, 0.0, 0.0], np.float32)
    n = len(wrists)
    k_range, k_depth, k_plane, k_means = jax.random.split(jax.random.key(seed), 4)

    def fuse_stage(possible, readings, used):
        centres_v = voxel_centres(grid)  # inside the program: no folded (V, 3) constant
        readings = readings.replace(valid=readings.valid & (jnp.arange(n) < used))
        mask = candidate_mask(possible, centres_v, tx, rx, readings, delta=0.035,
                              voxel_size=voxel_size, max_outliers=0)
        centres, centre_valid = masked_kmeans(k_means, centres_v, mask, k=4, iters=10)
        ids = cluster_labels(centres_v, mask, centres, centre_valid)
        return dict(possible=possible, candidates=mask, cluster_ids=ids, readings=readings,
                    centres=centres, centre_valid=centre_valid)

    @jax.jit
    def pipeline():
        possible, depths, stages = empty_grid(grid), [], []
        readings = jax.vmap(sample_range, in_axes=(0, None, 0, 0, None, None, None))(
            jax.random.split(k_range, n), jnp.asarray(tag), jnp.asarray(tx), jnp.asarray(rx),
            jnp.array([1.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.0]), RFConfig(outlier_rate=0.0))
        for i in range(n):
            depth = render_depth(scene, cam_pos[i], cam_rot[i], intr,
                                 key=jax.random.fold_in(k_depth, i), noise_coeff=0.005,
                                 dropout=0.01)
            points, valid = deproject(depth, intr, cam_pos[i], cam_rot[i])
            plane, _ = fit_table_plane(jax.random.fold_in(k_plane, i), points, valid)
            possible = carve(grid, possible, depth, intr, cam_pos[i], cam_rot[i], plane)
            depths.append(depth)
            if i == 0:
                stages.append(fuse_stage(possible, readings, 1))
        stages.append(fuse_stage(possible, readings, n))
        return jnp.stack(depths), stages

    depths, (first, last) = pipeline()
    fig, axes = plt.subplots(2, 3, figsize=(17, 11.5),
                             gridspec_kw={"width_ratios": [1.0, 1.25, 0.95]})
    fig.suptitle("Dense RF-visual geometric fusion (RFusion §3). Top: one vantage point, as in "
                 "Fig. 3c: the view carves away the space it sees free, the table bounds the "
                 "rest,\nand one range reading cuts a shell through that dense cloud; the tag "
                 "hidden under the pile stays a candidate. Bottom: four vantage points narrow "
                 "it to the tag.", fontsize=12)
    fusion_figure(depths[:1], intr, cam_pos[:1], cam_rot[:1], grid, tx=tx[:1], rx=rx[:1],
                  tag=tag, axes=axes[0], stage="1 vantage point", show_view=0,
                  **{k: v for k, v in first.items() if k not in ("readings",)},
                  readings=first["readings"].replace(
                      round_trip=first["readings"].round_trip[:1],
                      valid=first["readings"].valid[:1]))
    fusion_figure(depths, intr, cam_pos, cam_rot, grid, tx=tx, rx=rx, tag=tag, axes=axes[1],
                  stage=f"{n} vantage points", show_view=-1, **last)
    _finish(fig, bottom=0.06)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
