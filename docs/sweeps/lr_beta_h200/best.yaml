# rfusion sweep: the best of its combinations (train.learning_rate=0.0005, reward.beta=0.5), 0/2 seeds meeting the issue-5 bar
workspace:
  lower:
  - -0.35
  - -0.5
  - 0.0
  upper:
  - 0.35
  - 0.5
  - 0.3
  reach_lower:
  - -0.35
  - -0.5
  - 0.3
  reach_upper:
  - 0.35
  - 0.5
  - 0.5
wrist:
  tx_offset:
  - 0.04
  - 0.0
  - 0.0
  rx_offset:
  - -0.04
  - 0.0
  - 0.0
  camera_offset:
  - 0.0
  - 0.06
  - 0.0
  antenna_axis:
  - 1.0
  - 0.0
  - 0.0
rf:
  model: gaussian
  delta: 0.035
  outlier_rate: 0.05
  outlier_max: 0.3
  snr_ref_db: 22.0
  ref_distance: 0.5
  snr_threshold_db: 3.0
  coupling_floor: 0.0001
channel:
  hop_start: 950000000.0
  hop_stop: 1200000000.0
  hop_step: 27000000.0
  max_low_hops: 10
  sweep_retries: 4
  integration_db: 44.8
  min_hops: 3
  multipath_scale: 0.054
  scatterers: 4
  tag_delay_std: 0.005
  table_index: 1.606
  table_thickness: 0.025
  max_round_trip: 4.0
  candidates: 200
  refine_rounds: 5
  first_path_fraction: 0.5
  min_separation: 0.5
camera:
  width: 64
  height: 40
  hfov_deg: 65.0
  vfov_deg: 40.0
  max_range: 2.0
  noise_coeff: 0.0
  dropout: 0.0
fusion:
  voxel_size: 0.02
  k: 4
  kmeans_iters: 10
  cluster_sample: 256
  max_outlier_readings: 1
  ransac_hypotheses: 64
  ransac_threshold: 0.01
features:
  dop_cap: 1.0
  singular_tol: 1.0e-06
localize:
  iterations: 15
  damping: 0.001
  max_step: 0.1
  loss: soft_l1
  screen_loss: cauchy
  loss_scale: 0.02
  outlier_threshold: 0.07
  max_outliers: 2
  min_inliers: 3
  stop_tol: 0.01
  stop_consecutive: 2
reward:
  zeta: 5.0
  beta: 0.5
  eta: 0.1
env:
  action_grid:
  - 0.4
  - 0.6
  - 0.05
  action_steps:
  - 0.1
  - 0.15
  - 0.025
  max_vantage_points: 13
  success_radius: 0.02
  pregrasp_height: 0.3
  rotation_step_deg: 45.0
  max_rotations: 3
  use_vision: true
  start_points: 1
  start_yaw_max_deg: 180.0
grasp:
  attention_radius: 0.05
  attention_from_size: false
  attention_size_scale: 0.5
  crop_size: 96
  crop_fov_deg: 40.0
  view_height: 0.4
  min_surface_height: 0.005
  sigma: 2.0
  max_width_px: 64.0
  stroke: 0.085
  width_margin: 0.01
  clearance: 0.003
  grasp_depth: 0.02
  refine: true
  refine_angle_step_deg: 10.0
  refine_angles: 9
  refine_one_sided: true
  refine_samples: 257
  retry_exclusion_radius: 0.02
  wide_replans: 23
  climbs: 2
  climb_height: 0.025
grasp_train:
  seed: 0
  bank: data/train.npz
  val_banks: data/eval_*.npz
  train_crops: 3000
  target_banks: data/grasp_train_nlos_*.npz
  target_crops: 1000
  crop_slots: 16
  steps: 2000
  batch_size: 16
  patch_size: 96
  learning_rate: 0.001
  estimate_noise: 0.02
  zoom_min: 0.8
  zoom_max: 1.25
  rotate: true
  depth_noise: 0.005
  dropout: 0.002
  max_tilt_deg: 30.0
  log_interval: 50
  checkpoint_interval: 500
retrieval:
  fingertip_offset:
  - 0.0
  - 0.0
  - -0.17
  closing_samples: 64
  grip_compliance: 0.06
  lift_height: 0.2
  verify_tolerance: 0.2
  verify_readings: 3
  absent_offset: 0.25
  relocalize_tolerance: 0.07
  max_empty_grasps: 3
  max_picks: 12
  max_localizations: 3
  settle_steps: 500
  carry_readings: 6
  resettle_radius: 0.15
train:
  seed: 0
  num_envs: 1024
  gamma: 0.9
  learning_rate: 0.0005
  buffer_size: 500000
  min_buffer: 20000
  batch_size: 256
  iterations: 6000
  updates_per_iteration: 8
  reset_fraction: 0.25
  target_update_interval: 50
  double_dqn: true
  eps_start: 1.0
  eps_end: 0.05
  eps_decay_fraction: 0.6
  hidden:
  - 256
  - 256
  bank: data/train.npz
  eval_bank: data/eval_nlos_one_pile.npz
  eval_episodes: 128
  log_interval: 100
  checkpoint_interval: 1000
  stop_tol: 0.02
  stop_consecutive: 3
scenes:
  timestep: 0.002
  settle_steps: 1000
  solver_iterations: 4
  ls_iterations: 8
  angular_damping: 0.002
  train_objects: 35
  max_piles: 3
  eval_slots: 16
  min_distractors: 5
  max_distractors: 15
  pile_spread: 0.05
  pile_margin: 0.15
  max_speed: 0.05
  max_spin: 1.0
  max_penetration: 0.003
  max_attempts: 100
  visibility_points: 64
  camera_grid: 5
  los_visible: 0.5
hardware:
  host: 192.168.1.10
  rtde_port: 30004
  gripper_host: ''
  gripper_port: 63352
  ranger: llrp
  reader_host: 192.168.1.20
  reader_port: 5084
  epc: ''
  camera_serial: ''
  camera_width: 848
  camera_height: 480
  camera_fps: 30
  camera_near_m: 0.3
  depth_filters: false
  world_in_base:
  - 0.5
  - 0.0
  - 0.0
  world_yaw_deg: 0.0
  speed: 0.1
  acceleration: 0.3
  max_speed: 0.25
  max_acceleration: 0.8
  min_fingertip_z: 0.01
  arrive_tolerance: 0.005
  arrive_yaw_tolerance_deg: 0.5
  set_aside_position:
  - 0.3
  - -0.45
  - 0.25
  connect_timeout_s: 3.0
  call_timeout_s: 5.0
  move_timeout_s: 30.0
  max_staleness_s: 0.5
  rtde_watchdog_hz: 10.0
  gripper_speed: 128
  gripper_force: 64
  gripper_stroke: 0.085
  gripper_open_pos: 0
  gripper_closed_pos: 255
  llrp_freq_start_hz: 902750000.0
  llrp_freq_step_hz: 500000.0
  llrp_dwell_s: 1.0
  llrp_channel_time_s: 0.4
  llrp_min_channels: 8
  llrp_phase_calibration: ''
  max_round_trip: 3.0
  noise_floor_dbm: -80.0
  range_offset: 0.0
  bladerf_reader_serial: ''
  bladerf_hopper_serial: ''
  bladerf_sample_rate: 4000000.0
  bladerf_samples: 60000
  bladerf_max_low_snr: 10
  bladerf_retries: 4
  sim_bank: data/eval_nlos_one_pile.npz
  sim_scene: 0
  ggcnn: checkpoints/ggcnn.msgpack
