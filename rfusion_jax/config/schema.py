"""The configuration's schema: every section as a frozen dataclass whose fields carry a
default, a one-line doc and, where it matters, a valid range, checked on construction
(`ConfigError` names the dotted key and the bad value). Loading and overrides are in
`rfusion_jax.config.loading`.

Offers `Config`, its sections (`WorkspaceConfig`, `WristConfig`, `RFConfig`, ... `HardwareConfig`)
and `ConfigError`.
"""

from __future__ import annotations

import math

from rfusion_jax.config.channel import ChannelConfig
from rfusion_jax.config.fields import ConfigError, Vec3, _field, _frozen, _Section


@_frozen
class WorkspaceConfig(_Section):
    """World-frame boxes (docs/architecture.md §2): objects on the table, and the wrist's reach."""

    lower: Vec3 = _field((-0.35, -0.5, 0.0), "object workspace lower corner (m), §7")
    upper: Vec3 = _field((0.35, 0.5, 0.3), "object workspace upper corner (m), 0.7 x 1 x 0.3 m")
    reach_lower: Vec3 = _field((-0.35, -0.5, 0.3), "wrist reach box lower corner (m)")
    reach_upper: Vec3 = _field((0.35, 0.5, 0.5), "wrist reach box upper corner (m)")

    def check(self):
        for lo, hi, name in ((self.lower, self.upper, "upper"),
                             (self.reach_lower, self.reach_upper, "reach_upper")):
            if any(b <= a for a, b in zip(lo, hi)):
                raise ConfigError(name, hi, "must exceed its lower corner on every axis")


@_frozen
class WristConfig(_Section):
    """Hand-eye calibration: sensor offsets in the wrist frame (x forward, z up, yaw about z)."""

    tx_offset: Vec3 = _field((0.04, 0.0, 0.0), "transmit antenna phase centre (m)")
    rx_offset: Vec3 = _field((-0.04, 0.0, 0.0), "receive antenna phase centre (m)")
    camera_offset: Vec3 = _field((0.0, 0.06, 0.0), "camera optical centre (m)")
    antenna_axis: Vec3 = _field((1.0, 0.0, 0.0), "linear polarization axis of both antennas")

    def check(self):
        if math.hypot(*self.antenna_axis) < 1e-6:
            raise ConfigError("antenna_axis", self.antenna_axis, "must be a non-zero vector")


@_frozen
class RFConfig(_Section):
    """Ranging model (§3 Step 1, §4.3, §6.1)."""

    model: str = _field("gaussian", "reading model: gaussian (the paper's simulator, §6.2) or "
                        "channel (the wideband channel and estimator, `channel.*`)",
                        choices=("gaussian", "channel"))
    delta: float = _field(0.035, "δ: 90th percentile of round-trip error (m), Eq. 1-2, fn. 1",
                          lo=0.0, lo_open=True)
    outlier_rate: float = _field(0.05, "probability that a reading is a multipath outlier",
                                 lo=0.0, hi=1.0)
    outlier_max: float = _field(0.3, "outliers add a uniform extra path in [0, this] (m)", lo=0.0)
    snr_ref_db: float = _field(22.0, "SNR of a co-polarized tag at ref_distance (dB)")
    ref_distance: float = _field(0.5, "one-way distance at which SNR = snr_ref_db (m)",
                                 lo=0.0, lo_open=True)
    snr_threshold_db: float = _field(3.0, "readings below this SNR are discarded (dB), §4.3")
    coupling_floor: float = _field(1e-4, "floor on the polarization coupling, avoids log(0)",
                                   lo=0.0, lo_open=True, hi=1.0)

    @property
    def sigma(self) -> float:
        """Gaussian σ with 90% of errors within δ: δ / Φ⁻¹(0.95) (fn. 1: ≈ 2.13 cm)."""
        return self.delta / 1.6448536269514722


@_frozen
class CameraConfig(_Section):
    """Wrist depth camera (RealSense D415-like, §6.1)."""

    width: int = _field(64, "image width (px)", lo=1)
    height: int = _field(40, "image height (px)", lo=1)
    hfov_deg: float = _field(65.0, "horizontal field of view (deg)", lo=1.0, hi=179.0)
    vfov_deg: float = _field(40.0, "vertical field of view (deg)", lo=1.0, hi=179.0)
    max_range: float = _field(2.0, "farthest depth returned (m); beyond reads 0",
                              lo=0.0, lo_open=True)
    noise_coeff: float = _field(0.0, "depth noise σ = coeff * z^2 (1/m)", lo=0.0)
    dropout: float = _field(0.0, "probability a pixel reads 0", lo=0.0, hi=1.0)


@_frozen
class FusionConfig(_Section):
    """Dense RF-visual geometric fusion (§3)."""

    voxel_size: float = _field(0.01, "voxel edge (m): 1 cm for evaluation, coarser for training",
                               lo=0.0, lo_open=True)
    k: int = _field(4, "k-means clusters of the candidate region (fn. 2)", lo=1)
    kmeans_iters: int = _field(10, "fixed Lloyd iterations", lo=1)
    cluster_sample: int = _field(256, "candidates drawn (stratified) for k-means each step",
                                 lo=1)
    max_outlier_readings: int = _field(1, "readings a candidate may violate Eq. 2 for", lo=0)
    ransac_hypotheses: int = _field(64, "table-plane RANSAC hypotheses", lo=1)
    ransac_threshold: float = _field(0.01, "table-plane inlier distance (m)", lo=0.0, lo_open=True)


@_frozen
class FeaturesConfig(_Section):
    """RF-visual encoding (§4.1)."""

    dop_cap: float = _field(1.0, "RF-DOP σ cap (dimensionless, Eq. 5): < 3 readings, singular",
                            lo=0.0, lo_open=True)
    singular_tol: float = _field(1e-6, "AᵀA is singular when λmin / λmax falls below this",
                                 lo=0.0, lo_open=True, hi=1.0)


@_frozen
class LocalizeConfig(_Section):
    """Robust trilateration (§4.3) and the stopping rule (§8.2)."""

    iterations: int = _field(15, "Levenberg-Marquardt iterations per solve", lo=1)
    damping: float = _field(1e-3, "initial LM damping λ", lo=0.0, lo_open=True)
    max_step: float = _field(0.1, "longest LM step (m): a trust region for flat valleys",
                             lo=0.0, lo_open=True)
    loss: str = _field("soft_l1", "robust loss on residuals", choices=("linear", "soft_l1",
                                                                        "huber", "cauchy"))
    screen_loss: str = _field("cauchy", "loss of the outlier-screening fit",
                              choices=("linear", "soft_l1", "huber", "cauchy"))
    loss_scale: float = _field(0.02, "robust loss scale (m), about σ", lo=0.0, lo_open=True)
    outlier_threshold: float = _field(0.07, "|residual| above which a reading is rejected (m)",
                                      lo=0.0, lo_open=True)
    max_outliers: int = _field(2, "most readings rejected, largest residual first", lo=0)
    min_inliers: int = _field(3, "inliers needed for a 3D fix", lo=3)
    stop_tol: float = _field(0.04, "stopping rule: estimates agree within this (m), §8.2",
                             lo=0.0, lo_open=True)
    stop_consecutive: int = _field(2, "stopping rule: over this many consecutive vantage points",
                                   lo=2)


@_frozen
class RewardConfig(_Section):
    """R = ζ - β d_total - η N_actions (§4.2, fn. 5)."""

    zeta: float = _field(5.0, "ζ: reward for a successful grasp")
    beta: float = _field(1.0, "β: cost per metre travelled", lo=0.0)
    eta: float = _field(0.1, "η: cost per vantage point", lo=0.0)


@_frozen
class EnvConfig(_Section):
    """Search environment (§4.2, fn. 6)."""

    action_grid: Vec3 = _field((0.4, 0.6, 0.05), "extent of the action grid around the wrist (m)",
                               lo=0.0)
    action_steps: Vec3 = _field((0.1, 0.15, 0.025), "grid steps in x, y, z (m)",
                                lo=0.0, lo_open=True)
    max_vantage_points: int = _field(13, "measurement history slots (Fig. 8 goes to 13)", lo=3)
    success_radius: float = _field(0.03, "a grasp closes on the target within this (m)",
                                   lo=0.0, lo_open=True)
    pregrasp_height: float = _field(0.3, "height of the pre-grasp pose above the estimate (m)",
                                    lo=0.0)
    rotation_step_deg: float = _field(45.0, "gripper yaw step to recover polarization (deg)",
                                      lo=0.0, lo_open=True, hi=180.0)
    max_rotations: int = _field(3, "yaw steps tried at a vantage point before giving up", lo=0)
    use_vision: bool = _field(True, "carve the dense cloud with depth images (§3); false: RF "
                              "only, RFusion (RL, No Vision) of §9.2b")
    start_points: int = _field(1, "random vantage points before the policy acts (§9.1: 1; "
                               "§9.2b RL, No Vision: 3)", lo=1)
    start_yaw_max_deg: float = _field(180.0, "initial gripper yaw uniform in [0, this) (deg); "
                                      "0 starts at yaw 0 (Table 1)", lo=0.0, hi=180.0)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """Points per axis of the action grid: 5 x 5 x 3 = 75 for the paper's grid."""
        return tuple(int(round(g / s)) + 1 for g, s in zip(self.action_grid, self.action_steps))

    def check(self):
        for g, s in zip(self.action_grid, self.action_steps):
            if abs(g / s - round(g / s)) > 1e-6:
                raise ConfigError("action_steps", self.action_steps,
                                  f"must divide action_grid {self.action_grid} evenly")
        if self.start_points >= self.max_vantage_points:
            raise ConfigError("start_points", self.start_points,
                              f"must be below max_vantage_points ({self.max_vantage_points})")


@_frozen
class GraspConfig(_Section):
    """RF-visual grasping (§5, §6.3)."""

    attention_radius: float = _field(0.05, "RF attention mask radius around the estimate (m)",
                                     lo=0.0, lo_open=True)
    attention_from_size: bool = _field(False, "adapt the mask radius to the target's size "
                                       "(§5 fn. 10) when the caller knows it")
    attention_size_scale: float = _field(0.5, "adapted radius: max(attention_radius, this x "
                                         "the target's longest extent)", lo=0.0, lo_open=True)
    crop_size: int = _field(96, "side of the square GG-CNN depth crop (px), a multiple of 12",
                            lo=12)
    crop_fov_deg: float = _field(40.0, "field of view of the crop (deg): the central square of "
                                 "the D415 view", lo=1.0, hi=179.0)
    view_height: float = _field(0.4, "height of the grasping view's camera above the estimate "
                                "(m), §5: from the 0.3 m pre-grasp height a buried target's "
                                "cover, 10-25 cm up, fills the 40° crop and hides its edges",
                                lo=0.0, lo_open=True)
    min_surface_height: float = _field(0.005, "pixels whose surface lies below this height "
                                       "(m) are the table, never a grasp", lo=0.0)
    sigma: float = _field(2.0, "Gaussian σ smoothing GG-CNN's output maps (px)", lo=0.0)
    max_width_px: float = _field(64.0, "gripper opening (px) that width 1 stands for",
                                 lo=0.0, lo_open=True)
    stroke: float = _field(0.085, "gripper stroke (m): Robotiq 2F-85", lo=0.0, lo_open=True)
    width_margin: float = _field(0.01, "opening beyond the predicted width (m), up to the stroke",
                                 lo=0.0)
    clearance: float = _field(0.003, "slack (m) the open fingertips must leave about the chord "
                              "of the item they close on: a grasp is planned only where the "
                              "chord fits the fingertips' spacing minus this (a one-sided grasp "
                              "puts it beyond the edge it sees); 3 mm leaves the paperback "
                              "(14.0 cm, 5 mm under the 14.5 cm reach) 2 mm for the chord's "
                              "pixel error", lo=0.0)
    grasp_depth: float = _field(0.02, "fingertips close this far below the surface seen (m), "
                                "at most half the height above the table", lo=0.0)
    refine: bool = _field(True, "refine GG-CNN's grasp on the depth crop: centre it on the top "
                          "item's chord, across the direction its chords at angles about "
                          "GG-CNN's fit")
    refine_angle_step_deg: float = _field(10.0, "refinement: spacing of the candidate closing "
                                          "angles about GG-CNN's (deg)", lo=0.0, lo_open=True,
                                          hi=90.0)
    refine_angles: int = _field(9, "refinement: candidate angles on each side of GG-CNN's "
                                "(0 keeps its angle, refining the centre and width); 9 of "
                                "10° span every closing direction, which GG-CNN's angle on a "
                                "cover filling the crop misses by 70° (median)", lo=0)
    refine_one_sided: bool = _field(True, "refinement: an item running off the crop on one "
                                    "side is grasped across its seen edge, fully open")
    refine_samples: int = _field(257, "refinement: depth samples along each closing line, "
                                 "which spans the reach either side of the pixel", lo=3)
    retry_exclusion_radius: float = _field(0.02, "after a grasp that lifted nothing, pixels "
                                           "this near its centre in x-y are not picked (m): "
                                           "about a fingertip's width, a third of a small item "
                                           "(4-7 cm across), so a retry closes elsewhere; 0 "
                                           "repeats the grasp",
                                           lo=0.0)
    wide_replans: int = _field(23, "with refine: the planner refines this many peaks beyond "
                               "GG-CNN's best (each retry_exclusion_radius from the better "
                               "ones) and takes the best grasp whose hold it verified (0: the "
                               "best peak alone, invalid when unverified); 2 cm apart, about "
                               "20 peaks tile the 5 cm mask, so 24 try every part of it", lo=0)
    climbs: int = _field(2, "a grasp whose closing line, between the open fingertips, passes "
                         "under a surface more than climb_height above the closing height is "
                         "re-planned at that surface (the fingers stop on it first), up to "
                         "this many times (0: never)", lo=0)
    climb_height: float = _field(0.025, "a surface seen this far above the closing height "
                                 "between the open fingertips is something else on top (m): "
                                 "grasp_depth plus 5 mm, under the 3 cm of the thinnest items",
                                 lo=0.0)

    def check(self):
        if self.crop_size % 12:
            raise ConfigError("crop_size", self.crop_size, "must be a multiple of 12 (GG-CNN "
                              "strides 3 x 2 x 2)")


@_frozen
class GraspTrainConfig(_Section):
    """GG-CNN training on simulated top-down crops (agents/grasping/train.py)."""

    seed: int = _field(0, "PRNG seed")
    bank: str = _field("data/train.npz", "scenes of the training crops, relative to the "
                       "repository")
    val_banks: str = _field("data/eval_*.npz", "glob of the held-out validation banks (every "
                            "designated target)")
    train_crops: int = _field(12000, "training crops rendered before training", lo=1)
    target_banks: str = _field("data/grasp_train_nlos_*.npz", "glob of banks with designated "
                               "targets (never the validation banks) whose targets' crops are "
                               "added: the covers over buried targets")
    target_crops: int = _field(4000, "augmented crops above target_banks' designated targets, "
                               "added to train_crops (0: none)", lo=0)
    crop_slots: int = _field(16, "a training crop renders this many objects nearest its centre",
                             lo=1)
    steps: int = _field(20000, "Adam steps", lo=1)
    batch_size: int = _field(32, "crops per step", lo=1)
    patch_size: int = _field(96, "a step trains on random square cuts of this size (px) of its "
                             "crops, a multiple of 12, at most grasp.crop_size", lo=12)
    learning_rate: float = _field(1e-3, "Adam learning rate, cosine-decayed to 10%",
                                  lo=0.0, lo_open=True)
    estimate_noise: float = _field(0.02, "σ of the crop centre's error about the tag (m)", lo=0.0)
    zoom_min: float = _field(0.8, "zoom: camera height scaled by U(zoom_min, zoom_max)",
                             lo=0.0, lo_open=True)
    zoom_max: float = _field(1.25, "zoom: upper end of the camera-height scale",
                             lo=0.0, lo_open=True)
    rotate: bool = _field(True, "rotation: camera yaw uniform in [0, 2π)")
    depth_noise: float = _field(0.005, "depth noise σ = this · z² (1/m)", lo=0.0)
    dropout: float = _field(0.002, "probability a crop pixel reads 0", lo=0.0, hi=1.0)
    max_tilt_deg: float = _field(30.0, "boxes tilted more, and capsules standing within this "
                                 "of vertical, are special (labels)", lo=0.0, hi=90.0)
    log_interval: int = _field(500, "steps between progress reports", lo=1)
    checkpoint_interval: int = _field(2000, "steps between checkpoints and validations", lo=1)

    def check(self):
        if self.zoom_max < self.zoom_min:
            raise ConfigError("zoom_max", self.zoom_max, f"must be at least zoom_min "
                              f"{self.zoom_min}")
        if self.patch_size % 12:
            raise ConfigError("patch_size", self.patch_size, "must be a multiple of 12")


@_frozen
class RetrievalConfig(_Section):
    """The retrieval loop in simulation (§5, §8.3, §9.3, §9.5; envs/retrieval.py)."""

    fingertip_offset: Vec3 = _field((0.0, 0.0, -0.17), "fingertip centre in the wrist frame "
                                    "(m): the 2F-85's pads below the wrist antennas, §6.1")
    closing_samples: int = _field(64, "points along the closing line that find the held item",
                                  lo=3)
    grip_compliance: float = _field(0.06, "an item this much wider than the opening still "
                                    "fits (m): the paper's occluders fold, ours are rigid", lo=0.0)
    lift_height: float = _field(0.2, "the gripper rises this far with what it holds (m), §5",
                                lo=0.0, lo_open=True)
    verify_tolerance: float = _field(0.2, "a held target reads within this of the antenna-to-"
                                     "fingertip round trip (m), §5 Grasping Verification: its "
                                     "tag may sit half an item's length (12 cm) from the "
                                     "fingertips, a tag left in the pile reads at least twice "
                                     "lift_height (0.4 m) longer", lo=0.0, lo_open=True)
    verify_readings: int = _field(3, "readings from the lifted wrist; the hold is verified "
                                  "when one matches (multipath only lengthens a path)", lo=1)
    absent_offset: float = _field(0.25, "an unreadable hold is checked from this far beside the "
                                  "pre-grasp pose (m), where a vertical dipole reads", lo=0.0)
    relocalize_tolerance: float = _field(0.07, "re-localize when the reading before a retry "
                                         "is this far from the estimate's round trip (m), §5",
                                         lo=0.0, lo_open=True)
    max_empty_grasps: int = _field(3, "abort after this many consecutive grasps that lift "
                                   "nothing, §9.5", lo=1)
    max_picks: int = _field(12, "grasp attempts of one episode before it counts as failed",
                            lo=1)
    max_localizations: int = _field(3, "localization rounds of one episode (the first plus "
                                    "re-localizations after the target moved), §5", lo=1)
    settle_steps: int = _field(500, "physics steps the rest re-settles for after a lift "
                               "(MuJoCo C rollout)", lo=1)
    carry_readings: int = _field(6, "ordered multi-item retrieval: at most this many readings "
                                 "of a later item's tag, the newest valid ones taken at earlier "
                                 "vantage points, start its localization round", lo=0)
    resettle_radius: float = _field(0.15, "ordered multi-item retrieval: after a lift the "
                                    "carved cloud is restored within this x-y distance of the "
                                    "grasp, where the pile may have re-settled (m)", lo=0.0)


@_frozen
class TrainConfig(_Section):
    """DQN training (§6.3)."""

    seed: int = _field(0, "PRNG seed")
    num_envs: int = _field(256, "parallel environments (each iteration steps all of them)", lo=1)
    gamma: float = _field(0.9, "discount factor γ", lo=0.0, hi=1.0)
    learning_rate: float = _field(1e-3, "Adam learning rate", lo=0.0, lo_open=True)
    final_lr_fraction: float = _field(1.0, "cosine decay of the learning rate over "
                                      "iterations x updates_per_iteration gradient steps to "
                                      "this fraction of learning_rate (1: constant)",
                                      lo=0.0, hi=1.0)
    buffer_size: int = _field(100_000, "replay buffer capacity (transitions)", lo=1)
    min_buffer: int = _field(10_000, "transitions collected before learning starts", lo=1)
    batch_size: int = _field(128, "minibatch size", lo=1)
    iterations: int = _field(20_000, "iterations: one step of every env, then the updates", lo=1)
    updates_per_iteration: int = _field(1, "gradient steps per iteration", lo=1)
    reset_fraction: float = _field(0.25, "fresh episode starts computed per iteration, as a "
                                   "fraction of num_envs; a finished episode waits for one "
                                   "(envs.search.auto_reset)", lo=0.0, lo_open=True, hi=1.0)
    target_update_interval: int = _field(100, "iterations between target-network copies", lo=1)
    double_dqn: bool = _field(True, "double DQN target: online argmax, target value")
    eps_start: float = _field(1.0, "ε-greedy: initial exploration rate", lo=0.0, hi=1.0)
    eps_end: float = _field(0.05, "ε-greedy: final exploration rate", lo=0.0, hi=1.0)
    eps_decay_fraction: float = _field(0.5, "fraction of iterations over which ε decays",
                                       lo=0.0, lo_open=True, hi=1.0)
    hidden: tuple[int, int] = _field((256, 256), "Q-network hidden layer widths", lo=1)
    bank: str = _field("data/train.npz", "training scene bank, relative to the repository")
    eval_bank: str = _field("data/eval_nlos_one_pile.npz",
                            "bank of the periodic evaluation, relative to the repository")
    eval_episodes: int = _field(64, "episodes of each periodic evaluation", lo=1)
    log_interval: int = _field(100, "iterations between progress reports", lo=1)
    checkpoint_interval: int = _field(1000, "iterations between checkpoints (and evaluations)",
                                      lo=1)
    stop_tol: float = _field(0.04, "stopping rule of the training episodes (m), §8.2; the "
                             "trained policy is evaluated and deployed under localize.stop_tol",
                             lo=0.0, lo_open=True)
    stop_consecutive: int = _field(2, "stopping rule of the training episodes: consecutive "
                                   "vantage points (deployed: localize.stop_consecutive)", lo=2)

    def check(self):
        if self.min_buffer > self.buffer_size:
            raise ConfigError("min_buffer", self.min_buffer,
                              f"must not exceed buffer_size {self.buffer_size}")


@_frozen
class ScenesConfig(_Section):
    """Pile generator, evaluation categories and scene banks (§6.2, §7; envs/scenes/)."""

    timestep: float = _field(0.002, "physics timestep of the settling simulation (s)",
                             lo=0.0, lo_open=True)
    settle_steps: int = _field(1000, "physics steps a drop is settled for",
                               lo=1)
    solver_iterations: int = _field(4, "Newton solver iterations per step", lo=1)
    ls_iterations: int = _field(8, "Newton line-search iterations per step", lo=1)
    angular_damping: float = _field(0.002, "damping on the free joints' rotational dofs (N m s)",
                                    lo=0.0)
    train_objects: int = _field(35, "objects per training scene (§6.2)", lo=1)
    max_piles: int = _field(3, "training scenes have 0 to this many piles (§6.2)", lo=0)
    eval_slots: int = _field(16, "object slots of an evaluation scene: target + distractors",
                             lo=2)
    min_distractors: int = _field(5, "fewest non-target items of an evaluation scene (§7)", lo=1)
    max_distractors: int = _field(15, "most non-target items of an evaluation scene (§7)", lo=1)
    pile_spread: float = _field(0.05, "σ of a 5-object pile's drop positions about its centre "
                                "(m); grows as √(objects / 5)", lo=0.0, lo_open=True)
    pile_margin: float = _field(0.15, "pile centres keep this far inside the workspace (m)",
                                lo=0.0)
    max_speed: float = _field(0.05, "settled: every object's speed below this (m/s)",
                              lo=0.0, lo_open=True)
    max_spin: float = _field(1.0, "settled: every object's angular speed below this (rad/s)",
                             lo=0.0, lo_open=True)
    max_penetration: float = _field(0.003, "settled: no contact penetrates deeper than this (m)",
                                    lo=0.0, lo_open=True)
    max_attempts: int = _field(100, "drops tried per scene before the generator gives up", lo=1)
    visibility_points: int = _field(64, "points inside the target that visibility rays aim at",
                                    lo=1)
    camera_grid: int = _field(5, "camera positions per axis over the reach box's top and bottom",
                              lo=2)
    los_visible: float = _field(0.5, "LOS: share of target points seen from straight above",
                                lo=0.0, lo_open=True, hi=1.0)

    def check(self):
        if self.max_distractors < self.min_distractors:
            raise ConfigError("max_distractors", self.max_distractors,
                              f"must be at least min_distractors {self.min_distractors}")
        if self.max_distractors + 1 > self.eval_slots:
            raise ConfigError("eval_slots", self.eval_slots,
                              f"must hold the target and max_distractors {self.max_distractors}")


@_frozen
class HardwareConfig(_Section):
    """The robot of §6.1 (hardware/): addresses, safety limits, watchdogs, the tag, the sim.

    Hand-eye offsets are the `wrist` section; world poses are converted to the UR base frame
    with `world_in_base` and `world_yaw_deg`.
    """

    host: str = _field("192.168.1.10", "UR5e controller address (RTDE port 30004)")
    rtde_port: int = _field(30004, "RTDE port, probed before ur-rtde connects", lo=1, hi=65535)
    gripper_host: str = _field("", "Robotiq 2F-85 URCap address; empty: the same as host")
    gripper_port: int = _field(63352, "Robotiq URCap ASCII socket port", lo=1, hi=65535)
    ranger: str = _field("llrp", "RFID ranger: an LLRP reader (phase slope); bladerf (the two "
                         "radios of §6.1) is experimental and refused", choices=("llrp",
                                                                                 "bladerf"))
    reader_host: str = _field("192.168.1.20", "LLRP reader address")
    reader_port: int = _field(5084, "LLRP port", lo=1, hi=65535)
    epc: str = _field("", "EPC of the target tag (hex); required on the robot")
    camera_serial: str = _field("", "RealSense serial number; empty: the only one connected")
    camera_width: int = _field(848, "D415 depth stream width (px): nearest depth 0.29 m at 848, "
                               "0.44 m at 1280", lo=1)
    camera_height: int = _field(480, "D415 depth stream height (px)", lo=1)
    camera_fps: int = _field(30, "D415 depth stream frame rate", lo=1)
    camera_near_m: float = _field(0.3, "the camera must measure depth from this near (m): the "
                                  "pile is 0.3-0.5 m below it", lo=0.0, lo_open=True)
    depth_filters: bool = _field(False, "apply the spatial filter (temporal and hole filling "
                                 "are never used: they mix poses and invent depth)")
    world_in_base: Vec3 = _field((0.5, 0.0, 0.0), "world origin (table centre) in the UR base "
                                 "frame (m)")
    world_yaw_deg: float = _field(0.0, "world x axis about base z (deg)", lo=-180.0, hi=180.0)
    speed: float = _field(0.1, "tool speed of linear moves (m/s)", lo=0.0, lo_open=True)
    acceleration: float = _field(0.3, "tool acceleration of linear moves (m/s²)", lo=0.0,
                                 lo_open=True)
    max_speed: float = _field(0.25, "cap on any commanded tool speed (m/s)", lo=0.0,
                              lo_open=True, hi=1.0)
    max_acceleration: float = _field(0.8, "cap on any commanded tool acceleration (m/s²)",
                                     lo=0.0, lo_open=True, hi=3.0)
    min_fingertip_z: float = _field(0.01, "fingertips never go below this height (m)", lo=0.0)
    arrive_tolerance: float = _field(0.005, "a move has arrived within this distance of the "
                                     "commanded position (m)", lo=0.0, lo_open=True)
    arrive_yaw_tolerance_deg: float = _field(0.5, "a move has arrived within this angle of the "
                                             "commanded yaw (deg)", lo=0.0, lo_open=True)
    set_aside_position: Vec3 = _field((0.3, -0.45, 0.25), "wrist position (world, m) where a "
                                      "wrong item is put down (§5): a clear corner of the "
                                      "reach box, away from the piles")
    connect_timeout_s: float = _field(3.0, "an unreachable device fails within this (s)",
                                      lo=0.0, lo_open=True, hi=30.0)
    call_timeout_s: float = _field(5.0, "watchdog on every device call but moves (s)",
                                   lo=0.0, lo_open=True)
    move_timeout_s: float = _field(30.0, "watchdog on a move: stopped if longer (s)",
                                   lo=0.0, lo_open=True)
    max_staleness_s: float = _field(0.5, "readings older than this stop the arm (s)", lo=0.0,
                                    lo_open=True)
    rtde_watchdog_hz: float = _field(10.0, "the UR controller stops unless kicked this often",
                                     lo=0.0, lo_open=True)
    gripper_speed: int = _field(128, "Robotiq SPE (0-255)", lo=0, hi=255)
    gripper_force: int = _field(64, "Robotiq FOR (0-255)", lo=0, hi=255)
    gripper_stroke: float = _field(0.085, "2F-85 opening at its open end stop (m); 0 at the "
                                   "closed one", lo=0.0, lo_open=True)
    gripper_open_pos: int = _field(0, "POS of the 2F-85's open end stop, measured by rfusion "
                                   "calibrate-gripper", lo=0, hi=255)
    gripper_closed_pos: int = _field(255, "POS of the 2F-85's closed end stop, measured by "
                                     "rfusion calibrate-gripper", lo=0, hi=255)
    llrp_freq_start_hz: float = _field(902.75e6, "unused: channels map through the reader's "
                                       "hop table (kept so older checkpoints load)", lo=0.0,
                                       lo_open=True)
    llrp_freq_step_hz: float = _field(0.5e6, "unused: channels map through the reader's hop "
                                      "table (kept so older checkpoints load)", lo=0.0,
                                      lo_open=True)
    llrp_dwell_s: float = _field(1.0, "LLRP: shortest time reads are collected over the hops "
                                 "(s)", lo=0.0, lo_open=True)
    llrp_channel_time_s: float = _field(0.4, "LLRP: longest a hopping reader stays on one "
                                        "channel (s), FCC 15.247: 0.4", lo=0.0, lo_open=True)
    llrp_min_channels: int = _field(8, "LLRP: channels needed for a phase-slope range", lo=2)
    llrp_phase_calibration: str = _field("", "LLRP per-channel phase offsets written by rfusion "
                                         "calibrate-llrp, relative to the repository; empty: "
                                         "none")
    max_round_trip: float = _field(3.0, "round trips longer than this (m) are refused as "
                                   "implausible", lo=0.0, lo_open=True)
    noise_floor_dbm: float = _field(-80.0, "receiver noise floor: SNR = RSSI - this (dBm)")
    range_offset: float = _field(0.0, "system delay (cables) subtracted from round trips (m)")
    bladerf_reader_serial: str = _field("", "experimental, unused: BladeRF running the Gen2 reader")
    bladerf_hopper_serial: str = _field("", "experimental, unused: BladeRF that hops (§6.1)")
    bladerf_sample_rate: float = _field(4e6, "experimental, unused: BladeRF sample rate (Hz)",
                                        lo=0.0, lo_open=True)
    bladerf_samples: int = _field(60_000, "experimental, unused: BladeRF samples per hop", lo=64)
    bladerf_max_low_snr: int = _field(10, "experimental, unused: repeat a BladeRF sweep with "
                                      "more hops below the SNR threshold (§6.1)", lo=0)
    bladerf_retries: int = _field(4, "experimental, unused: most repeats of a BladeRF sweep",
                                  lo=0)
    sim_bank: str = _field("data/eval_nlos_one_pile.npz", "scene bank of the sim robot")
    sim_scene: int = _field(0, "scene of `sim_bank` the sim robot runs", lo=0)
    ggcnn: str = _field("checkpoints/ggcnn.msgpack", "GG-CNN weights of the grasp stage")

    def check(self):
        if self.speed > self.max_speed:
            raise ConfigError("speed", self.speed, f"must not exceed max_speed {self.max_speed}")
        if self.acceleration > self.max_acceleration:
            raise ConfigError("acceleration", self.acceleration,
                              f"must not exceed max_acceleration {self.max_acceleration}")
        if self.gripper_open_pos >= self.gripper_closed_pos:
            raise ConfigError("gripper_open_pos", self.gripper_open_pos,
                              f"must be below gripper_closed_pos {self.gripper_closed_pos}")
        if self.epc and not all(c in "0123456789abcdefABCDEF" for c in self.epc):
            raise ConfigError("epc", self.epc, "must be hexadecimal")


@_frozen
class Config(_Section):
    """The whole configuration."""

    workspace: WorkspaceConfig = _field(WorkspaceConfig, "workspace and reach boxes")
    wrist: WristConfig = _field(WristConfig, "hand-eye calibration")
    rf: RFConfig = _field(RFConfig, "ranging model")
    channel: ChannelConfig = _field(ChannelConfig, "wideband backscatter channel (rf.model: "
                                    "channel)")
    camera: CameraConfig = _field(CameraConfig, "depth camera")
    fusion: FusionConfig = _field(FusionConfig, "geometric fusion")
    features: FeaturesConfig = _field(FeaturesConfig, "RF-visual encoding")
    localize: LocalizeConfig = _field(LocalizeConfig, "trilateration and stopping")
    reward: RewardConfig = _field(RewardConfig, "reward weights")
    env: EnvConfig = _field(EnvConfig, "search environment")
    grasp: GraspConfig = _field(GraspConfig, "grasping")
    grasp_train: GraspTrainConfig = _field(GraspTrainConfig, "GG-CNN training")
    retrieval: RetrievalConfig = _field(RetrievalConfig, "retrieval loop")
    train: TrainConfig = _field(TrainConfig, "DQN training")
    scenes: ScenesConfig = _field(ScenesConfig, "pile generator and scene banks")
    hardware: HardwareConfig = _field(HardwareConfig, "the robot, its sensors and safety")
