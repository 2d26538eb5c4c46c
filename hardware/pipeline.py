"""The functions training ran, as the robot runs them (§4, §6.1): one jitted search step of the
policy (`Pipeline`, compiled once per config and policy file by `load_pipeline`), the GG-CNN
grasp planner (`load_planner`), and the conversions of device readings into the pipeline's
inputs (`resample_depth`, `to_range_reading`).

At each vantage point `Pipeline.decide` runs `SearchEnv.update` (carve, fuse, trilaterate),
`SearchEnv.is_done` (the stopping rule, §8.2), `SearchEnv.observation` and the greedy
Q-network in one call; `Pipeline.target` is the chosen point of the action grid, clipped to the
reach box (`SearchEnv.clip_to_reach`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.search import SearchEnv
from hardware.interfaces import TagReading
from rfusion_jax.config import ChannelConfig, Config, HardwareConfig
from rfusion_jax.files import REPO_ROOT
from rfusion_jax.types import GraspPose, Intrinsics, RangeReading


def resample_depth(depth: np.ndarray, src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """The z-depth image `dst` would see from the same optical centre and axes as `src`:
    nearest `src` pixel of each `dst` ray, 0 where the ray leaves the `src` image.

    Z-depth is the same in both images (one optical frame), so values are copied, not scaled.
    """
    depth = np.asarray(depth, np.float32)
    if depth.shape != (src.height, src.width):
        raise ValueError(f"depth frame has shape {depth.shape}, its intrinsics say "
                         f"{(src.height, src.width)}")
    v, u = np.mgrid[0:dst.height, 0:dst.width]
    us = np.rint(src.fx * (u - dst.cx) / dst.fx + src.cx).astype(np.int64)
    vs = np.rint(src.fy * (v - dst.cy) / dst.fy + src.cy).astype(np.int64)
    inside = (us >= 0) & (us < src.width) & (vs >= 0) & (vs < src.height)
    out = depth[np.clip(vs, 0, src.height - 1), np.clip(us, 0, src.width - 1)]
    return np.where(inside & np.isfinite(out), out, 0.0).astype(np.float32)


def to_range_reading(cfg: Config, tag: TagReading) -> RangeReading:
    """The device's reading as the pipeline's `RangeReading`, with the training rule for
    validity (`rf.sample_range`: SNR at least `rf.snr_threshold_db`, finite)."""
    ok = bool(tag.valid and math.isfinite(tag.round_trip) and math.isfinite(tag.snr_db)
              and tag.snr_db >= cfg.rf.snr_threshold_db)
    return RangeReading(round_trip=jnp.float32(tag.round_trip if ok else 0.0),
                        snr_db=jnp.float32(tag.snr_db if math.isfinite(tag.snr_db) else 0.0),
                        valid=jnp.asarray(ok))


class Pipeline:
    """The functions training used, jitted once (`load_pipeline` caches them per config and
    policy file): `decide(state, key, wrist, yaw, depth, reading, fit_plane)` -> (state, obs,
    action) and `target(state, action)` -> the clipped wrist target."""

    def __init__(self, cfg: Config, network, params):
        from agents.search.dqn import greedy_policy
        self.cfg, self.env = cfg, SearchEnv(cfg)
        env, policy = self.env, greedy_policy(network, params)

        def decide(s, key, wrist, yaw, depth, reading, fit_plane):
            k_plane, k_fuse = jax.random.split(key)
            s = env.update(s, wrist, yaw, depth, reading, k_plane, k_fuse, fit_plane)
            s = s.replace(done=env.is_done(s))
            obs = env.observation(s)
            return s, obs, policy(obs)

        self.decide = jax.jit(decide, static_argnames="fit_plane")
        self.target = jax.jit(lambda s, a: env.clip_to_reach(s.wrist + env.actions[a]))

    def blank(self, wrist: np.ndarray, yaw: float):
        return self.env.blank_state(None, jnp.asarray(wrist, jnp.float32),  # no truth here
                                    jnp.asarray(yaw, jnp.float32))

    def warm_up(self) -> None:
        """Compiles everything before any device is touched (no long pause mid-run)."""
        i = self.env.intrinsics
        s = self.blank(np.zeros(3), 0.0)
        depth = jnp.zeros((i.height, i.width))
        reading = RangeReading(jnp.float32(0.0), jnp.float32(0.0), jnp.asarray(False))
        key = jax.random.PRNGKey(0)
        for first in (True, False):
            s1, _, a = self.decide(s, key, s.wrist, s.yaw, depth, reading, fit_plane=first)
        jax.block_until_ready(self.target(s1, a))


@functools.lru_cache(maxsize=4)
def _pipeline(cfg: Config, policy: str, sha256: str) -> Pipeline:
    from agents.search.dqn import load_policy
    _, network, params, _ = load_policy(policy)
    return Pipeline(cfg, network, params)


def load_pipeline(cfg: Config, policy) -> Pipeline:
    """The pipeline of `cfg` with the policy file `policy`, compiled once per process (replays
    and repeated runs reuse it; the `hardware` and `channel` sections, which it never reads, are
    left out of the key: the robot's readings come from its ranger, so a replay that changes
    an estimator setting, `rfusion replay --set channel.*`, compiles nothing new)."""
    return _pipeline(dataclasses.replace(cfg, hardware=HardwareConfig(), channel=ChannelConfig()),
                     str(policy), file_hash(policy))


@functools.lru_cache(maxsize=4)
def load_planner(cfg: Config) -> Callable[..., GraspPose]:
    """GG-CNN (`hardware.ggcnn`) with the RF attention mask, the planner of the simulated loop
    (`agents.evaluation.retrieval.grasp_planner`), jitted once per config: `planner(depth, cam_pos,
    cam_rot, estimate, avoid) -> GraspPose` (`envs.retrieval.Plan`)."""
    from agents.evaluation.retrieval import grasp_planner
    from agents.grasping.ggcnn import load_ggcnn
    network, params, _ = load_ggcnn(REPO_ROOT / cfg.hardware.ggcnn, cfg)
    return grasp_planner(cfg, network, params)[1]




def file_hash(path: Path) -> str:
    """The sha256 (hex) of the file at `path`."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
