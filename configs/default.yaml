# rfusion-jax default configuration: what the vectorized setting does best.
# Every key is documented in rfusion_jax/config.py; run `rfusion config` to list them.
# configs/paper.yaml holds the paper's constants; configs/smoke.yaml is sized for tests.

workspace:  # workspace and reach boxes
  lower: [-0.35, -0.5, 0.0]  # object workspace lower corner (m), §7
  upper: [0.35, 0.5, 0.3]  # object workspace upper corner (m), 0.7 x 1 x 0.3 m
  reach_lower: [-0.35, -0.5, 0.3]  # wrist reach box lower corner (m)
  reach_upper: [0.35, 0.5, 0.5]  # wrist reach box upper corner (m)

wrist:  # hand-eye calibration
  tx_offset: [0.04, 0.0, 0.0]  # transmit antenna phase centre (m)
  rx_offset: [-0.04, 0.0, 0.0]  # receive antenna phase centre (m)
  camera_offset: [0.0, 0.06, 0.0]  # camera optical centre (m)
  antenna_axis: [1.0, 0.0, 0.0]  # linear polarization axis of both antennas

rf:  # ranging model
  delta: 0.035  # δ: 90th percentile of round-trip error (m), Eq. 1-2, fn. 1
  outlier_rate: 0.05  # probability that a reading is a multipath outlier
  outlier_max: 0.3  # outliers add a uniform extra path in [0, this] (m)
  snr_ref_db: 22.0  # SNR of a co-polarized tag at ref_distance (dB)
  ref_distance: 0.5  # one-way distance at which SNR = snr_ref_db (m)
  snr_threshold_db: 3.0  # readings below this SNR are discarded (dB), §4.3
  coupling_floor: 0.0001  # floor on the polarization coupling, avoids log(0)

camera:  # depth camera
  width: 64  # image width (px)
  height: 40  # image height (px)
  hfov_deg: 65.0  # horizontal field of view (deg)
  vfov_deg: 40.0  # vertical field of view (deg)
  max_range: 2.0  # farthest depth returned (m); beyond reads 0
  noise_coeff: 0.0  # depth noise σ = coeff * z^2 (1/m)
  dropout: 0.0  # probability a pixel reads 0

fusion:  # geometric fusion
  voxel_size: 0.01  # voxel edge (m): 1 cm for evaluation, coarser for training
  k: 4  # k-means clusters of the candidate region (fn. 2)
  kmeans_iters: 10  # fixed Lloyd iterations
  cluster_sample: 256  # candidates drawn (stratified) for k-means each step
  max_outlier_readings: 1  # readings a candidate may violate Eq. 2 for
  ransac_hypotheses: 64  # table-plane RANSAC hypotheses
  ransac_threshold: 0.01  # table-plane inlier distance (m)

features:  # RF-visual encoding
  dop_cap: 1.0  # RF-DOP σ cap (dimensionless, Eq. 5): < 3 readings, singular
  singular_tol: 1e-06  # AᵀA is singular when λmin / λmax falls below this

localize:  # trilateration and stopping
  iterations: 15  # Levenberg-Marquardt iterations per solve
  damping: 0.001  # initial LM damping λ
  max_step: 0.1  # longest LM step (m): a trust region for flat valleys
  loss: soft_l1  # robust loss on residuals
  screen_loss: cauchy  # loss of the outlier-screening fit
  loss_scale: 0.02  # robust loss scale (m), about σ
  outlier_threshold: 0.07  # |residual| above which a reading is rejected (m)
  max_outliers: 2  # most readings rejected, largest residual first
  min_inliers: 3  # inliers needed for a 3D fix
  stop_tol: 0.04  # stopping rule: estimates agree within this (m), §8.2
  stop_consecutive: 2  # stopping rule: over this many consecutive vantage points

reward:  # reward weights
  zeta: 5.0  # ζ: reward for a successful grasp
  beta: 1.0  # β: cost per metre travelled
  eta: 0.1  # η: cost per vantage point

env:  # search environment
  action_grid: [0.4, 0.6, 0.05]  # extent of the action grid around the wrist (m)
  action_steps: [0.1, 0.15, 0.025]  # grid steps in x, y, z (m)
  max_vantage_points: 13  # measurement history slots (Fig. 8 goes to 13)
  success_radius: 0.03  # a grasp closes on the target within this (m)
  pregrasp_height: 0.3  # height of the pre-grasp pose above the estimate (m)
  rotation_step_deg: 45.0  # gripper yaw step to recover polarization (deg)
  max_rotations: 3  # yaw steps tried at a vantage point before giving up

grasp:  # grasping
  attention_radius: 0.05  # RF attention mask radius around the estimate (m)

train:  # DQN training
  seed: 0  # PRNG seed
  num_envs: 256  # parallel environments (each iteration steps all of them)
  gamma: 0.9  # discount factor γ
  learning_rate: 0.001  # Adam learning rate
  buffer_size: 100000  # replay buffer capacity (transitions)
  min_buffer: 10000  # transitions collected before learning starts
  batch_size: 128  # minibatch size
  iterations: 20000  # iterations: one step of every env, then the updates
  updates_per_iteration: 1  # gradient steps per iteration
  target_update_interval: 100  # iterations between target-network copies
  double_dqn: true  # double DQN target: online argmax, target value
  eps_start: 1.0  # ε-greedy: initial exploration rate
  eps_end: 0.05  # ε-greedy: final exploration rate
  eps_decay_fraction: 0.5  # fraction of iterations over which ε decays
  hidden: [256, 256]  # Q-network hidden layer widths
  bank: data/train.npz  # training scene bank, relative to the repository
  eval_bank: data/eval_nlos_one_pile.npz  # bank of the periodic evaluation, relative to the repository
  eval_episodes: 64  # episodes of each periodic evaluation
  log_interval: 100  # iterations between progress reports
  checkpoint_interval: 1000  # iterations between checkpoints (and evaluations)

scenes:  # pile generator and scene banks
  timestep: 0.002  # physics timestep of the settling simulation (s)
  settle_steps: 1000  # physics steps a drop is settled for (DESIGN §5: 600-1000)
  solver_iterations: 4  # Newton solver iterations per step (DESIGN §5)
  ls_iterations: 8  # Newton line-search iterations per step
  angular_damping: 0.002  # damping on the free joints' rotational dofs (N m s)
  train_objects: 35  # objects per training scene (§6.2)
  max_piles: 3  # training scenes have 0 to this many piles (§6.2)
  eval_slots: 16  # object slots of an evaluation scene: target + distractors
  min_distractors: 5  # fewest non-target items of an evaluation scene (§7)
  max_distractors: 15  # most non-target items of an evaluation scene (§7)
  pile_spread: 0.05  # σ of a 5-object pile's drop positions about its centre (m); grows as √(objects / 5)
  pile_margin: 0.15  # pile centres keep this far inside the workspace (m)
  max_speed: 0.05  # settled: every object's speed below this (m/s)
  max_spin: 1.0  # settled: every object's angular speed below this (rad/s)
  max_penetration: 0.003  # settled: no contact penetrates deeper than this (m)
  max_attempts: 100  # drops tried per scene before the generator gives up
  visibility_points: 64  # points inside the target that visibility rays aim at
  camera_grid: 5  # camera positions per axis over the reach box's top and bottom
  los_visible: 0.5  # LOS: share of target points seen from straight above
