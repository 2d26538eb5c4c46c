# rfusion-jax default configuration: what the vectorized setting does best.
# Every key is documented in rfusion_jax/config/; run `rfusion config` to list them.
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
  model: gaussian  # reading model: gaussian (the paper's simulator, §6.2) or channel (the wideband channel and estimator, `channel.*`)
  delta: 0.035  # δ: 90th percentile of round-trip error (m), Eq. 1-2, fn. 1
  outlier_rate: 0.05  # probability that a reading is a multipath outlier
  outlier_max: 0.3  # outliers add a uniform extra path in [0, this] (m)
  snr_ref_db: 22.0  # SNR of a co-polarized tag at ref_distance (dB)
  ref_distance: 0.5  # one-way distance at which SNR = snr_ref_db (m)
  snr_threshold_db: 3.0  # readings below this SNR are discarded (dB), §4.3
  coupling_floor: 0.0001  # floor on the polarization coupling, avoids log(0)

channel:  # wideband backscatter channel (rf.model: channel)
  hop_start: 950000000.0  # first hop (Hz), §6.1
  hop_stop: 1200000000.0  # last hop at most this (Hz), §6.1
  hop_step: 27000000.0  # hop step (Hz), §6.1: 10 hops
  max_low_hops: 10  # a sweep with more hops than this below rf.snr_threshold_db is repeated, §6.1
  sweep_retries: 4  # most repeats of a sweep, §6.1
  integration_db: 44.8  # gain of each hop's channel estimate over the per-sample SNR (dB): 10 log10 of the 30,000 samples per tag state of a hop (hardware.bladerf_samples = 60,000, two states)
  min_hops: 3  # hops above threshold a reading needs (hardware/bladerf_ranger.py)
  multipath_scale: 0.071  # FITTED ASSUMPTION: amplitude of all multipath, the table's image and the scatterers (relative to a direct path of the same length), chosen so that line-of-sight readings (channel.line_of_sight: no item in either direct path's first Fresnel zone) have a 90th-percentile round-trip error of δ = 3.5 cm (§3 fn. 1; benchmarks/fit_multipath.py)
  scatterers: 4  # items nearest the tag that scatter (a handful, issue 17)
  tag_delay_std: 0.005  # σ of the tag's phase delay b on what it sits on (m); an assumption, the paper gives none
  table_index: 1.606  # table's refractive index: chipboard εr = 2.58, ITU-R P.2040-1 Table 3
  table_thickness: 0.025  # table top thickness (m); an assumption (25 mm chipboard)
  max_round_trip: 4.0  # the estimator's candidate round trips span [0, this] (m)
  candidates: 200  # candidate round trips of the matched filter
  refine_rounds: 5  # rounds of continuous refinement of each path's delay
  first_path_fraction: 0.5  # first path: the earliest with at least this fraction of the strongest amplitude
  min_separation: 0.5  # a second path closer than this many resolutions c/B to the first is merged into it (Rayleigh)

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
  use_vision: true  # carve the dense cloud with depth images (§3); false: RF only, RFusion (RL, No Vision) of §9.2b
  start_points: 1  # random vantage points before the policy acts (§9.1: 1; §9.2b RL, No Vision: 3)
  start_yaw_max_deg: 180.0  # initial gripper yaw uniform in [0, this) (deg); 0 starts at yaw 0 (Table 1)

grasp:  # grasping
  attention_radius: 0.05  # RF attention mask radius around the estimate (m)
  attention_from_size: false  # adapt the mask radius to the target's size (§5 fn. 10) when the caller knows it
  attention_size_scale: 0.5  # adapted radius: max(attention_radius, this x the target's longest extent)
  crop_size: 96  # side of the square GG-CNN depth crop (px), a multiple of 12
  crop_fov_deg: 40.0  # field of view of the crop (deg): the central square of the D415 view
  view_height: 0.4  # height of the grasping view's camera above the estimate (m), §5: from the 0.3 m pre-grasp height a buried target's cover, 10-25 cm up, fills the 40° crop and hides its edges
  min_surface_height: 0.005  # pixels whose surface lies below this height (m) are the table, never a grasp
  sigma: 2.0  # Gaussian σ smoothing GG-CNN's output maps (px)
  max_width_px: 64.0  # gripper opening (px) that width 1 stands for
  stroke: 0.085  # gripper stroke (m): Robotiq 2F-85
  width_margin: 0.01  # opening beyond the predicted width (m), up to the stroke
  clearance: 0.003  # slack (m) the open fingertips must leave about the chord of the item they close on: a grasp is planned only where the chord fits the fingertips' spacing minus this (a one-sided grasp puts it beyond the edge it sees); 3 mm leaves the paperback (14.0 cm, 5 mm under the 14.5 cm reach) 2 mm for the chord's pixel error
  grasp_depth: 0.02  # fingertips close this far below the surface seen (m), at most half the height above the table
  refine: true  # refine GG-CNN's grasp on the depth crop: centre it on the top item's chord, across the direction its chords at angles about GG-CNN's fit
  refine_angle_step_deg: 10.0  # refinement: spacing of the candidate closing angles about GG-CNN's (deg)
  refine_angles: 9  # refinement: candidate angles on each side of GG-CNN's (0 keeps its angle, refining the centre and width); 9 of 10° span every closing direction, which GG-CNN's angle on a cover filling the crop misses by 70° (median)
  refine_one_sided: true  # refinement: an item running off the crop on one side is grasped across its seen edge, fully open
  refine_samples: 257  # refinement: depth samples along each closing line, which spans the reach either side of the pixel
  retry_exclusion_radius: 0.02  # after a grasp that lifted nothing, pixels this near its centre in x-y are not picked (m): about a fingertip's width, a third of a small item (4-7 cm across), so a retry closes elsewhere; 0 repeats the grasp
  wide_replans: 23  # with refine: the planner refines this many peaks beyond GG-CNN's best (each retry_exclusion_radius from the better ones) and takes the best grasp whose hold it verified (0: the best peak alone, invalid when unverified); 2 cm apart, about 20 peaks tile the 5 cm mask, so 24 try every part of it
  climbs: 2  # a grasp whose closing line, between the open fingertips, passes under a surface more than climb_height above the closing height is re-planned at that surface (the fingers stop on it first), up to this many times (0: never)
  climb_height: 0.025  # a surface seen this far above the closing height between the open fingertips is something else on top (m): grasp_depth plus 5 mm, under the 3 cm of the thinnest items

grasp_train:  # GG-CNN training
  seed: 0  # PRNG seed
  bank: data/train.npz  # scenes of the training crops, relative to the repository
  val_banks: data/eval_*.npz  # glob of the held-out validation banks (every designated target)
  train_crops: 12000  # training crops rendered before training
  target_banks: data/grasp_train_nlos_*.npz  # glob of banks with designated targets (never the validation banks) whose targets' crops are added: the covers over buried targets
  target_crops: 4000  # augmented crops above target_banks' designated targets, added to train_crops (0: none)
  crop_slots: 16  # a training crop renders this many objects nearest its centre
  steps: 20000  # Adam steps
  batch_size: 32  # crops per step
  patch_size: 96  # a step trains on random square cuts of this size (px) of its crops, a multiple of 12, at most grasp.crop_size
  learning_rate: 0.001  # Adam learning rate, cosine-decayed to 10%
  estimate_noise: 0.02  # σ of the crop centre's error about the tag (m)
  zoom_min: 0.8  # zoom: camera height scaled by U(zoom_min, zoom_max)
  zoom_max: 1.25  # zoom: upper end of the camera-height scale
  rotate: true  # rotation: camera yaw uniform in [0, 2π)
  depth_noise: 0.005  # depth noise σ = this · z² (1/m)
  dropout: 0.002  # probability a crop pixel reads 0
  max_tilt_deg: 30.0  # boxes tilted more, and capsules standing within this of vertical, are special (labels)
  log_interval: 500  # steps between progress reports
  checkpoint_interval: 2000  # steps between checkpoints and validations

retrieval:  # retrieval loop
  fingertip_offset: [0.0, 0.0, -0.17]  # fingertip centre in the wrist frame (m): the 2F-85's pads below the wrist antennas, §6.1
  closing_samples: 64  # points along the closing line that find the held item
  grip_compliance: 0.06  # an item this much wider than the opening still fits (m): the paper's occluders fold, ours are rigid
  lift_height: 0.2  # the gripper rises this far with what it holds (m), §5
  verify_tolerance: 0.2  # a held target reads within this of the antenna-to-fingertip round trip (m), §5 Grasping Verification: its tag may sit half an item's length (12 cm) from the fingertips, a tag left in the pile reads at least twice lift_height (0.4 m) longer
  verify_readings: 3  # readings from the lifted wrist; the hold is verified when one matches (multipath only lengthens a path)
  absent_offset: 0.25  # an unreadable hold is checked from this far beside the pre-grasp pose (m), where a vertical dipole reads
  relocalize_tolerance: 0.07  # re-localize when the reading before a retry is this far from the estimate's round trip (m), §5
  max_empty_grasps: 3  # abort after this many consecutive grasps that lift nothing, §9.5
  max_picks: 12  # grasp attempts of one episode before it counts as failed
  max_localizations: 3  # localization rounds of one episode (the first plus re-localizations after the target moved), §5
  settle_steps: 500  # physics steps the rest re-settles for after a lift (MuJoCo C rollout)
  carry_readings: 6  # ordered multi-item retrieval: at most this many readings of a later item's tag, the newest valid ones taken at earlier vantage points, start its localization round
  resettle_radius: 0.15  # ordered multi-item retrieval: after a lift the carved cloud is restored within this x-y distance of the grasp, where the pile may have re-settled (m)

train:  # DQN training
  seed: 0  # PRNG seed
  num_envs: 256  # parallel environments (each iteration steps all of them)
  gamma: 0.9  # discount factor γ
  learning_rate: 0.001  # Adam learning rate
  final_lr_fraction: 1.0  # cosine decay of the learning rate over iterations x updates_per_iteration gradient steps to this fraction of learning_rate (1: constant)
  buffer_size: 100000  # replay buffer capacity (transitions)
  min_buffer: 10000  # transitions collected before learning starts
  batch_size: 128  # minibatch size
  iterations: 20000  # iterations: one step of every env, then the updates
  updates_per_iteration: 1  # gradient steps per iteration
  reset_fraction: 0.25  # fresh episode starts computed per iteration, as a fraction of num_envs; a finished episode waits for one (envs.search.auto_reset)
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
  stop_tol: 0.04  # stopping rule of the training episodes (m), §8.2; the trained policy is evaluated and deployed under localize.stop_tol
  stop_consecutive: 2  # stopping rule of the training episodes: consecutive vantage points (deployed: localize.stop_consecutive)

scenes:  # pile generator and scene banks
  timestep: 0.002  # physics timestep of the settling simulation (s)
  settle_steps: 1000  # physics steps a drop is settled for
  solver_iterations: 4  # Newton solver iterations per step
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

hardware:  # the robot, its sensors and safety
  host: 192.168.1.10  # UR5e controller address (RTDE port 30004)
  rtde_port: 30004  # RTDE port, probed before ur-rtde connects
  gripper_host: ""  # Robotiq 2F-85 URCap address; empty: the same as host
  gripper_port: 63352  # Robotiq URCap ASCII socket port
  ranger: llrp  # RFID ranger: an LLRP reader (phase slope); bladerf (the two radios of §6.1) is experimental and refused
  reader_host: 192.168.1.20  # LLRP reader address
  reader_port: 5084  # LLRP port
  epc: ""  # EPC of the target tag (hex); required on the robot
  camera_serial: ""  # RealSense serial number; empty: the only one connected
  camera_width: 848  # D415 depth stream width (px): nearest depth 0.29 m at 848, 0.44 m at 1280
  camera_height: 480  # D415 depth stream height (px)
  camera_fps: 30  # D415 depth stream frame rate
  camera_near_m: 0.3  # the camera must measure depth from this near (m): the pile is 0.3-0.5 m below it
  depth_filters: false  # apply the spatial filter (temporal and hole filling are never used: they mix poses and invent depth)
  world_in_base: [0.5, 0.0, 0.0]  # world origin (table centre) in the UR base frame (m)
  world_yaw_deg: 0.0  # world x axis about base z (deg)
  speed: 0.1  # tool speed of linear moves (m/s)
  acceleration: 0.3  # tool acceleration of linear moves (m/s²)
  max_speed: 0.25  # cap on any commanded tool speed (m/s)
  max_acceleration: 0.8  # cap on any commanded tool acceleration (m/s²)
  min_fingertip_z: 0.01  # fingertips never go below this height (m)
  arrive_tolerance: 0.005  # a move has arrived within this distance of the commanded position (m)
  arrive_yaw_tolerance_deg: 0.5  # a move has arrived within this angle of the commanded yaw (deg)
  set_aside_position: [0.3, -0.45, 0.25]  # wrist position (world, m) where a wrong item is put down (§5): a clear corner of the reach box, away from the piles
  connect_timeout_s: 3.0  # an unreachable device fails within this (s)
  call_timeout_s: 5.0  # watchdog on every device call but moves (s)
  move_timeout_s: 30.0  # watchdog on a move: stopped if longer (s)
  max_staleness_s: 0.5  # readings older than this stop the arm (s)
  rtde_watchdog_hz: 10.0  # the UR controller stops unless kicked this often
  gripper_speed: 128  # Robotiq SPE (0-255)
  gripper_force: 64  # Robotiq FOR (0-255)
  gripper_stroke: 0.085  # 2F-85 opening at its open end stop (m); 0 at the closed one
  gripper_open_pos: 0  # POS of the 2F-85's open end stop, measured by rfusion calibrate-gripper
  gripper_closed_pos: 255  # POS of the 2F-85's closed end stop, measured by rfusion calibrate-gripper
  llrp_freq_start_hz: 902750000.0  # unused: channels map through the reader's hop table (kept so older checkpoints load)
  llrp_freq_step_hz: 500000.0  # unused: channels map through the reader's hop table (kept so older checkpoints load)
  llrp_dwell_s: 1.0  # LLRP: shortest time reads are collected over the hops (s)
  llrp_channel_time_s: 0.4  # LLRP: longest a hopping reader stays on one channel (s), FCC 15.247: 0.4
  llrp_min_channels: 8  # LLRP: channels needed for a phase-slope range
  llrp_phase_calibration: ""  # LLRP per-channel phase offsets written by rfusion calibrate-llrp, relative to the repository; empty: none
  max_round_trip: 3.0  # round trips longer than this (m) are refused as implausible
  noise_floor_dbm: -80.0  # receiver noise floor: SNR = RSSI - this (dBm)
  range_offset: 0.0  # system delay (cables) subtracted from round trips (m)
  bladerf_reader_serial: ""  # experimental, unused: BladeRF running the Gen2 reader
  bladerf_hopper_serial: ""  # experimental, unused: BladeRF that hops (§6.1)
  bladerf_sample_rate: 4000000.0  # experimental, unused: BladeRF sample rate (Hz)
  bladerf_samples: 60000  # experimental, unused: BladeRF samples per hop
  bladerf_max_low_snr: 10  # experimental, unused: repeat a BladeRF sweep with more hops below the SNR threshold (§6.1)
  bladerf_retries: 4  # experimental, unused: most repeats of a BladeRF sweep
  sim_bank: data/eval_nlos_one_pile.npz  # scene bank of the sim robot
  sim_scene: 0  # scene of `sim_bank` the sim robot runs
  ggcnn: checkpoints/ggcnn.msgpack  # GG-CNN weights of the grasp stage
