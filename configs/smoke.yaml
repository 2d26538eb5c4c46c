# Small enough for tests and CI: a few environments, coarse voxels, tiny images, short runs.

camera:
  width: 16
  height: 10
fusion:
  voxel_size: 0.05
  kmeans_iters: 3
  ransac_hypotheses: 8
localize:
  iterations: 8
  max_outliers: 1
env:
  max_vantage_points: 6
train:
  num_envs: 4
  buffer_size: 256
  min_buffer: 64
  batch_size: 16
  iterations: 20
scenes:
  settle_steps: 300
  train_objects: 8
  eval_slots: 8
  min_distractors: 3
  max_distractors: 6
  visibility_points: 16
  camera_grid: 3
