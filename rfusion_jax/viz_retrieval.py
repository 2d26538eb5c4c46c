"""Figures of the retrieval loop: Fig. 10, Fig. 14 and Table 2 from their JSON dicts, and an
animated top-down view of one retrieval episode (`rfusion demo`).

matplotlib is imported inside the functions (Agg backend), so importing this module is cheap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rfusion_jax.types import Intrinsics, Scene
from rfusion_jax.viz import _pyplot

_LABELS = {"los_scattered": "LOS\nscattered", "los_one_pile": "LOS\n1 pile",
           "nlos_one_pile": "NLOS\n1 pile", "nlos_two_piles": "NLOS\n2 piles",
           "nlos_big_small_pile": "NLOS\nbig + small"}


def _save(fig, path) -> Path:
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_fig10(path, fig10: dict) -> Path:
    """Mean retrieval efficiency against the injected localization error, with 95% intervals
    (Fig. 10, §8.3), beside the paper's means."""
    plt = _pyplot()
    ours = fig10["rfusion"]
    cms = sorted(ours, key=float)
    x = np.array([float(c) for c in cms])
    mean = np.array([ours[c]["mean_efficiency"] for c in cms])
    err = np.array([[mean[i] - ours[c]["ci95_low"], ours[c]["ci95_high"] - mean[i]]
                    for i, c in enumerate(cms)]).T
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.bar(np.arange(len(x)) - 0.18, mean, 0.36, yerr=err, capsize=4, label="ours (simulation)")
    paper = [fig10["paper_mean_efficiency"].get(c) for c in cms]
    ax.bar(np.arange(len(x)) + 0.18, [np.nan if p is None else p for p in paper], 0.36,
           label="paper (real robot)", color="tab:gray")
    ax.set_xticks(np.arange(len(x)), [f"{c} cm" for c in cms])
    ax.set_xlabel("injected localization error")
    ax.set_ylabel("mean retrieval efficiency (1 / picks)")
    ax.set_ylim(0, 1.05)
    ax.set_title("Fig. 10: retrieval efficiency vs localization error\n(LOS scenes, 95% CI)")
    ax.legend()
    return _save(fig, path)


def save_fig14(path, fig14: dict) -> Path:
    """Median picks per scenario with 10th-90th percentile bars (Fig. 14, §9.3): RFusion,
    vision-only mechanical search and the paper's medians; a dashed line splits LOS / NLOS."""
    plt = _pyplot()
    cats = list(fig14["rfusion"])
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for dx, (name, label) in zip((-0.2, 0.2), (("rfusion", "RFusion (ours)"),
                                               ("vision_only", "vision-only search (ours)"))):
        rows = [fig14[name].get(c, {}) for c in cats]
        med = np.array([r.get("median_picks", np.nan) for r in rows], float)
        lo = med - np.array([r.get("p10_picks", np.nan) for r in rows], float)
        hi = np.array([r.get("p90_picks", np.nan) for r in rows], float) - med
        ax.errorbar(np.arange(len(cats)) + dx, med, yerr=[lo, hi], fmt="o", capsize=4,
                    label=label)
    paper = [fig14["paper_median_picks"].get(c) for c in cats]
    ax.scatter(np.arange(len(cats)), [np.nan if p is None else p for p in paper], marker="x",
               color="k", label="paper median (RFusion)")
    n_los = sum(c.startswith("los") for c in cats)
    if 0 < n_los < len(cats):
        ax.axvline(n_los - 0.5, ls="--", color="gray")
    ax.set_xticks(np.arange(len(cats)), [_LABELS.get(c, c) for c in cats])
    ax.set_ylabel("picks until the target is retrieved")
    ax.set_title("Fig. 14: picks per scenario (median, 10th-90th percentile)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def save_table2(path, table2: dict) -> Path:
    """End-to-end success rate per scenario (Table 2, §9.5) beside the paper's."""
    plt = _pyplot()
    ours = table2["rfusion"]
    cats = list(ours)
    fig, ax = plt.subplots(figsize=(7.5, 4))
    x = np.arange(len(cats))
    ax.bar(x - 0.18, [100 * ours[c]["success_rate"] for c in cats], 0.36,
           label="ours (simulation)")
    paper = [table2["paper_successes_of_10"].get(c) for c in cats]
    ax.bar(x + 0.18, [np.nan if p is None else 10 * p for p in paper], 0.36, color="tab:gray",
           label="paper (10 trials each)")
    for i, c in enumerate(cats):
        ax.text(i - 0.18, 100 * ours[c]["success_rate"] + 1,
                f"{ours[c]['successes']}/{ours[c]['n']}", ha="center", fontsize=8)
    ax.set_xticks(x, [_LABELS.get(c, c) for c in cats])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 110)
    ax.set_title("Table 2: end-to-end success (abort after 3 empty grasps)")
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def overview_camera(height: float = 1.25, size: int = 160) -> tuple[np.ndarray, np.ndarray,
                                                                     Intrinsics]:
    """(cam_pos, cam_rot, intrinsics) of a camera straight above the workspace centre at
    `height`, image x along world x, wide enough for the 0.7 m x 1 m table."""
    from rfusion_jax.camera import top_down_rotation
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
    plt = _pyplot()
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
    import jax

    from rfusion_jax.camera import render_depth
    cam_pos, cam_rot, intr = overview_camera(height, size)
    depth = np.asarray(jax.jit(render_depth, static_argnums=(3, 4))(scene, cam_pos, cam_rot,
                                                                     intr, 3.0))
    return {"depth": depth, "cam_pos": cam_pos, "intrinsics": intr}
