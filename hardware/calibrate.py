"""Hand-eye calibration of the wrist camera (`rfusion calibrate`) around OpenCV's
`calibrateHandEye` (Tsai-Lenz by default).

Input: N ≥ 3 pairs of poses recorded while a calibration board stays fixed on the table: the
flange in the robot base (from the arm) and the board in the camera (from a board detector).
Output: the camera's optical centre in the wrist frame (`wrist.camera_offset`, DESIGN §2) and
how far its axes are from the flange's (training assumes it looks straight down); the `wrist`
section (with the antenna offsets of `--config`) is written as a YAML fragment to merge into
the robot's config.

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


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    camera_offset: tuple[float, float, float]  # optical centre in the wrist frame (m)
    camera_in_flange: np.ndarray               # (3, 3) rotation of the optical axes
    tilt_deg: float                            # angle between those and the flange's axes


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
    cv2 = _cv2()
    if len(flange_in_base) != len(target_in_camera) or len(flange_in_base) < 3:
        raise ValueError(f"need at least 3 pose pairs of both kinds, got {len(flange_in_base)} "
                         f"flange poses and {len(target_in_camera)} board poses")
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
             "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
             "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}[method]
    r_g, t_g = zip(*[(np.asarray(r, np.float64), np.asarray(t, np.float64).reshape(3, 1))
                     for r, t in flange_in_base])
    r_t, t_t = zip(*[(np.asarray(r, np.float64), np.asarray(t, np.float64).reshape(3, 1))
                     for r, t in target_in_camera])
    rot, trans = cv2.calibrateHandEye(list(r_g), list(t_g), list(r_t), list(t_t), method=flags)
    offset = FLANGE_FROM_WRIST @ trans.reshape(3)  # the same axes flipped: its own inverse
    cos = (np.trace(rot) - 1.0) / 2.0
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
    return CameraCalibration(tuple(float(x) for x in offset), rot, tilt)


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

    from agents.checkpoint import write_atomic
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
            f"axes {cal.tilt_deg:.2f} deg from the flange's\n"
            + yaml.safe_dump({"wrist": hand_eye.section()}, sort_keys=False))
    out = Path(out_path)
    write_atomic(out, text.encode())
    return cal, out
