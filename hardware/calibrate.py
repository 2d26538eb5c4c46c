"""Hand-eye calibration of the wrist camera (`rfusion calibrate`) around OpenCV's
`calibrateHandEye` (Tsai-Lenz by default).

Input: N ≥ 3 pairs of poses recorded while a calibration board stays fixed on the table: the flange
in the robot base (from the arm) and the board in the camera (from a board detector). Output: the
camera's optical centre in the wrist frame (`wrist.camera_offset`, docs/architecture.md §2) and how
far its axes are from the flange's, split into the tilt of the optical axis (training assumes it
looks straight down) and the roll about it (an image turned in its own plane); the `wrist` section
(with the antenna offsets of `--config`) is written as a YAML fragment to merge into the robot's
config.

Checks. A X = X B is solvable only when the flange turned about at least two distinct axes
between poses: a set that only yaws (turns about one axis) leaves the offset along that axis
undetermined. `pose_set_conditioning` is the second singular value over the first of the
stacked rotation vectors of every relative flange motion (0 for one axis, 1 for an even
spread); sets below `MIN_CONDITIONING` are refused before calibrating. The residual is how far
the fixed board lands from one place when each pose's chain G X T is composed with the
result: the rms of the board origin's spread (m) and of its rotations' (deg).

    {"poses": [{"flange_in_base": {"position": [x, y, z], "rotation": [[...], [...], [...]]},
                "target_in_camera": {"position": [...], "rotation": [...]}}, ...]}
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from hardware.interfaces import FLANGE_FROM_WRIST, HandEye
from rfusion_jax.config import WristConfig

METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
MIN_CONDITIONING = 0.2  # below: the flange turned about (nearly) one axis only


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    camera_offset: tuple[float, float, float]  # optical centre in the wrist frame (m)
    camera_in_flange: np.ndarray               # (3, 3) rotation of the optical axes
    tilt_deg: float                            # optical axis from the flange's z axis
    roll_deg: float                            # turn about the optical axis
    residual_m: float                          # rms spread of the board origin
    residual_deg: float                        # rms spread of the board's rotation
    conditioning: float                        # `pose_set_conditioning` of the poses


def _angle(rotation: np.ndarray) -> float:
    """The rotation angle (rad) of a rotation matrix."""
    return math.acos(max(-1.0, min(1.0, (float(np.trace(rotation)) - 1.0) / 2.0)))


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """The axis-angle vector of a rotation of less than π (a relative flange motion)."""
    r = np.asarray(rotation, np.float64)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    return np.zeros(3) if norm < 1e-12 else _angle(r) * axis / norm


def pose_set_conditioning(flange_rotations: list[np.ndarray]) -> float:
    """σ₂/σ₁ of the rotation vectors of every relative motion Rᵢᵀ Rⱼ (module docstring)."""
    r = [np.asarray(x, np.float64) for x in flange_rotations]
    vecs = np.array([_rotvec(a.T @ b) for i, a in enumerate(r) for b in r[i + 1:]])
    s = np.linalg.svd(vecs, compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 1e-9 else 0.0


def roll_and_tilt(camera_in_flange: np.ndarray) -> tuple[float, float]:
    """(roll, tilt) in degrees of the camera's axes in the flange frame: the tilt of its optical
    (z) axis from the flange's z, and the twist about z left after that tilt (swing-twist:
    2 atan2(q_z, q_w) of the rotation's quaternion)."""
    r = np.asarray(camera_in_flange, np.float64)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(r[2, 2])))))
    w = 0.5 * math.sqrt(max(1.0 + float(np.trace(r)), 1e-12))
    z = (r[1, 0] - r[0, 1]) / (4.0 * w)
    return math.degrees(2.0 * math.atan2(z, w)), tilt


def board_residual(flange_in_base, target_in_camera, rot: np.ndarray, trans: np.ndarray
                   ) -> tuple[float, float]:
    """(rms m, rms deg) spread of the fixed board in the base, G X T over the pose pairs:
    of its origin about their mean, of its rotations from the first pose's."""
    boards = [(rg @ rot @ rt, rg @ (rot @ tt + trans) + tg)
              for (rg, tg), (rt, tt) in zip(flange_in_base, target_in_camera)]
    pos = np.array([t for _, t in boards])
    spread = np.sqrt(np.mean(np.sum((pos - pos.mean(axis=0)) ** 2, axis=1)))
    angles = np.array([_angle(boards[0][0].T @ r) for r, _ in boards[1:]])
    return float(spread), float(np.degrees(np.sqrt(np.mean(angles ** 2))))


def _cv2():
    try:
        import cv2
    except ImportError:
        raise ImportError("rfusion calibrate needs OpenCV: pip install -e '.[calibrate]'") from None
    return cv2


def calibrate_camera(flange_in_base: list[tuple[np.ndarray, np.ndarray]],
                     target_in_camera: list[tuple[np.ndarray, np.ndarray]],
                     method: str = "tsai") -> CameraCalibration:
    """The camera-to-flange transform X solving A X = X B over the pose pairs.

    Each pose is (rotation (3, 3), position (3,)): flange-to-base from the arm,
    target-to-camera from the board detector.
    """
    if len(flange_in_base) != len(target_in_camera) or len(flange_in_base) < 3:
        raise ValueError(f"need at least 3 pose pairs of both kinds, got {len(flange_in_base)} "
                         f"flange poses and {len(target_in_camera)} board poses")
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    conditioning = pose_set_conditioning([r for r, _ in flange_in_base])
    if conditioning < MIN_CONDITIONING:
        raise ValueError(f"the poses are nearly degenerate: the flange turned about one axis "
                         f"only (conditioning {conditioning:.3f} < {MIN_CONDITIONING}); add "
                         "poses tilted about other axes, not only yawed")
    cv2 = _cv2()
    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
             "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
             "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}[method]
    r_g, t_g = zip(*[(np.asarray(r, np.float64), np.asarray(t, np.float64).reshape(3, 1))
                     for r, t in flange_in_base])
    r_t, t_t = zip(*[(np.asarray(r, np.float64), np.asarray(t, np.float64).reshape(3, 1))
                     for r, t in target_in_camera])
    rot, trans = cv2.calibrateHandEye(list(r_g), list(t_g), list(r_t), list(t_t), method=flags)
    offset = FLANGE_FROM_WRIST @ trans.reshape(3)  # the same axes flipped: its own inverse
    roll, tilt = roll_and_tilt(rot)
    res_m, res_deg = board_residual(list(zip(r_g, (t.reshape(3) for t in t_g))),
                                    list(zip(r_t, (t.reshape(3) for t in t_t))), rot,
                                    trans.reshape(3))
    return CameraCalibration(tuple(float(x) for x in offset), rot, tilt, roll, res_m, res_deg,
                             conditioning)


def _pose(entry: dict, key: str, i: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        p = entry[key]
        r, t = np.asarray(p["rotation"], float), np.asarray(p["position"], float)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"poses[{i}].{key} must have 'position' (3) and 'rotation' (3x3)") \
            from None
    if r.shape != (3, 3) or t.shape != (3,) or not np.allclose(r @ r.T, np.eye(3), atol=1e-4):
        raise ValueError(f"poses[{i}].{key}: 'rotation' must be a 3x3 rotation matrix and "
                         "'position' a 3-vector")
    return r, t


def run_calibration(poses_path, out_path, method: str = "tsai",
                    wrist: WristConfig | None = None) -> tuple[CameraCalibration, Path]:
    """`rfusion calibrate`: reads the poses, calibrates, and atomically writes the `wrist`
    section: the calibrated camera with the antennas of `wrist` (default: the defaults)."""
    import yaml

    from rfusion_jax.files import write_atomic
    try:
        entries = json.loads(Path(poses_path).read_text())["poses"]
    except FileNotFoundError:
        raise ValueError(f"{poses_path}: no such poses file") from None
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"{poses_path}: expected JSON {{\"poses\": [...]}}") from None
    flange = [_pose(e, "flange_in_base", i) for i, e in enumerate(entries)]
    board = [_pose(e, "target_in_camera", i) for i, e in enumerate(entries)]
    cal = calibrate_camera(flange, board, method)
    hand_eye = dataclasses.replace(HandEye.from_config(wrist or WristConfig()),
                                   camera=cal.camera_offset)
    text = (f"# rfusion calibrate ({method}, {len(entries)} poses from {poses_path}); camera "
            f"axis tilted {cal.tilt_deg:.2f} deg, rolled {cal.roll_deg:.2f} deg; residual "
            f"{1000 * cal.residual_m:.2f} mm, {cal.residual_deg:.3f} deg; conditioning "
            f"{cal.conditioning:.2f}\n"
            + yaml.safe_dump({"wrist": hand_eye.section()}, sort_keys=False))
    out = Path(out_path)
    write_atomic(out, text.encode())
    return cal, out
