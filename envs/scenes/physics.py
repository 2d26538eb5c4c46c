"""Physics: the MJCF model of a scene (`build_model`), settling on MuJoCo's C rollout or MJX
(`settle`), and the check that a scene has settled (`check_settled`)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import mujoco
import numpy as np

from envs.scenes.library import LIBRARY
from rfusion_jax.types import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_SPHERE,
)

_ROLL_CHUNK = 100        # rollout steps per call (rollout returns every step's state)


def model_xml(items: Sequence[int], cfg) -> str:
    """MJCF of a scene: the table plane z = 0 (unbounded) and one free body per slot."""
    sc = cfg.scenes
    lines = [
        '<mujoco model="rfusion_pile">',
        f'  <option timestep="{sc.timestep!r}" iterations="{sc.solver_iterations}" '
        f'ls_iterations="{sc.ls_iterations}" solver="Newton"/>',
        # MJX sizes its contact buffers from these; MuJoCo's C engine ignores them.
        '  <custom><numeric name="max_contact_points" data="128"/>'
        '<numeric name="max_geom_pairs" data="256"/></custom>',
        '  <worldbody>',
        '    <geom name="table" type="plane" size="0 0 0.05" friction="0.6 0.005 0.0001"/>',
    ]
    names = {GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_BOX: "box"}
    for j, k in enumerate(items):
        it = LIBRARY[int(k)]
        size = " ".join(repr(float(s)) for s in it.size)
        lines.append(f'    <body name="slot{j}"><freejoint/><geom name="geom{j}" '
                     f'type="{names[it.geom_type]}" size="{size}" mass="{it.mass!r}" '
                     f'friction="{it.friction!r} 0.005 0.0001"/></body>')
    lines += ['  </worldbody>', '</mujoco>']
    return "\n".join(lines)


def build_model(items: Sequence[int], cfg) -> mujoco.MjModel:
    """The compiled scene model, with `angular_damping` on each free joint's rotational dofs."""
    model = mujoco.MjModel.from_xml_string(model_xml(items, cfg))
    damping = np.zeros((len(items), 6))
    damping[:, 3:] = cfg.scenes.angular_damping
    model.dof_damping[:] = damping.reshape(-1)
    return model


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, np.float64).reshape(-1))
    return q


def scene_model(scene, items: np.ndarray, cfg
                ) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray]:
    """(model, qpos, active): the MuJoCo model of the scene's active slots (`items` (M,): each
    slot's LIBRARY index), the free-joint qpos of their poses, and the active slot indices
    (geom k + 1 is slot active[k]; geom 0 is the table)."""
    active = np.flatnonzero(np.asarray(scene.active))
    pos, rot = np.asarray(scene.pos, np.float32), np.asarray(scene.rot, np.float32)
    model = build_model([int(items[j]) for j in active], cfg)
    qpos = np.concatenate([np.concatenate([pos[j], _quat(rot[j])]) for j in active])
    return model, qpos, active


def default_backend() -> str:
    """'mjx' on an accelerator, 'rollout' (MuJoCo's C engine) on CPU (docs/architecture.md §5)."""
    import jax
    return "rollout" if jax.default_backend() == "cpu" else "mjx"


def _settle_rollout(models, qpos, steps):
    from mujoco import rollout
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(models[0])
    states = []
    for m, q in zip(models, qpos):
        mujoco.mj_resetData(m, data)
        data.qpos[:] = q
        s = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, data, s, spec)
        states.append(s)
    state = np.asarray(states)
    threads = [mujoco.MjData(models[0]) for _ in range(max(1, min(os.cpu_count() or 1,
                                                                   len(models))))]
    done = 0
    while done < steps:
        n = min(_ROLL_CHUNK, steps - done)
        state = rollout.rollout(list(models), threads, state, nstep=n)[0][:, -1]
        done += n
    out_q, out_v = [], []
    for m, s in zip(models, state):
        mujoco.mj_setState(m, data, s, spec)
        out_q.append(data.qpos.copy())
        out_v.append(data.qvel.copy())
    return np.asarray(out_q), np.asarray(out_v)


def _settle_mjx(models, qpos, steps, batch: int = 1024):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    def put(m):  # geom_rbound_hfield is static but serves height fields only: share it
        mm = mjx.put_model(m)
        return mm.replace(_impl=mm._impl.replace(geom_rbound_hfield=hfield_rbound))

    hfield_rbound = mjx.put_model(models[0])._impl.geom_rbound_hfield
    first = put(models[0])
    _, treedef = jax.tree_util.tree_flatten(first)
    d0 = mjx.make_data(first)

    @jax.jit
    def run(stacked, q):
        def one(m, q):
            d = d0.replace(qpos=q)
            d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=steps)
            return d.qpos, d.qvel
        return jax.vmap(one)(stacked, q)

    out_q, out_v = [], []
    for start in range(0, len(models), batch):
        chunk = models[start:start + batch]
        leaves = []
        for m in chunk:
            lv, td = jax.tree_util.tree_flatten(put(m))
            if td != treedef:
                raise ValueError("MJX settles a batch in one program: every scene model must "
                                 "share the slot layout (see slot_layout)")
            leaves.append(lv)
        stacked = treedef.unflatten([jnp.stack(ls) for ls in zip(*leaves)])
        q, v = run(stacked, jnp.asarray(qpos[start:start + batch], jnp.float32))
        out_q.append(np.asarray(q, np.float64))
        out_v.append(np.asarray(v, np.float64))
    return np.concatenate(out_q), np.concatenate(out_v)


def settle(models: Sequence[mujoco.MjModel], qpos: np.ndarray, steps: int,
           backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Steps every scene from rest at `qpos` (B, nq) for `steps` steps; final (qpos, qvel).

    backend: 'rollout' (MuJoCo's C `mujoco.rollout`, threaded over scenes), 'mjx' (`mjx.step`
    under `lax.scan`, `vmap` over scenes, batches of 1024) or 'auto' (`default_backend()`).
    Models must share one structure (a bank's slot layout); they may differ in sizes, masses,
    friction.
    """
    backend = default_backend() if backend == "auto" else backend
    qpos = np.asarray(qpos, np.float64)
    if len(models) != len(qpos):
        raise ValueError(f"{len(models)} models but {len(qpos)} initial states")
    if backend == "rollout":
        return _settle_rollout(models, qpos, steps)
    if backend == "mjx":
        return _settle_mjx(models, qpos, steps)
    raise ValueError(f"unknown settling backend {backend!r}; use 'auto', 'rollout' or 'mjx'")


@dataclasses.dataclass(frozen=True)
class SettleCheck:
    """Settling verdict of one scene (MuJoCo's C engine, whatever backend settled it)."""

    ok: bool
    max_speed: float        # m/s over checked slots
    max_spin: float         # rad/s
    max_penetration: float  # m, >= 0, over contacts touching a checked slot
    reason: str             # '' when ok


def check_settled(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, slots: np.ndarray,
                  cfg) -> SettleCheck:
    """Speeds below `max_speed`/`max_spin` and penetration below `max_penetration` on `slots`.

    `slots` (M,) bool marks the slots checked (the used ones that ended in the workspace).
    Contacts are recomputed by `mj_forward` at the final state; a contact's `dist` < 0 is
    penetration.

    Args:
      model: the scene's MuJoCo model (`build_model`; geom 0 the table, geom j+1 slot j).
      qpos: (nq,) = (7M,) final free-joint positions (m) and quaternions.
      qvel: (nv,) = (6M,) final velocities (m/s, rad/s).
      slots: (M,) bool, the slots checked.
      cfg: the whole config (scenes.max_speed, max_spin, max_penetration).

    Returns:
      A `SettleCheck`: ok, the largest speed (m/s), spin (rad/s) and penetration (m), and the
      reason it failed ('' when ok).
    """
    sc = cfg.scenes
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)
    v = np.asarray(qvel).reshape(-1, 6)
    speed = np.linalg.norm(v[:, :3], axis=1)[slots]
    spin = np.linalg.norm(v[:, 3:], axis=1)[slots]
    checked_geom = np.concatenate([[False], slots])  # geom 0 is the table
    pen = 0.0
    for c in data.contact[:data.ncon] if data.ncon else []:
        if checked_geom[c.geom1] or checked_geom[c.geom2]:
            pen = max(pen, -float(c.dist))
    max_speed = float(speed.max(initial=0.0))
    max_spin = float(spin.max(initial=0.0))
    reason = ""
    if not np.all(np.isfinite(qpos)) or not np.all(np.isfinite(qvel)):
        reason = "non-finite state"
    elif max_speed > sc.max_speed:
        reason = f"speed {max_speed:.3f} m/s > {sc.max_speed}"
    elif max_spin > sc.max_spin:
        reason = f"spin {max_spin:.3f} rad/s > {sc.max_spin}"
    elif pen > sc.max_penetration:
        reason = f"penetration {1000 * pen:.1f} mm > {1000 * sc.max_penetration:.1f} mm"
    return SettleCheck(not reason, max_speed, max_spin, pen, reason)


def in_workspace(pos: np.ndarray, cfg) -> np.ndarray:
    """(M,) bool: centre inside the workspace's x-y box and not below z = -0.01."""
    lo, hi = np.asarray(cfg.workspace.lower), np.asarray(cfg.workspace.upper)
    xy = pos[:, :2]
    return np.all((xy >= lo[:2]) & (xy <= hi[:2]), axis=1) & (pos[:, 2] >= -0.01)
