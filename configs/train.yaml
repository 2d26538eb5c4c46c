# The shipped policy's training run (`rfusion train --config configs/train.yaml`): 2 cm voxels
# (8x fewer than the 1 cm evaluation grid, the coarser grid that issue 3 allows for training),
# thousands of parallel episodes, several gradient steps per iteration of the vectorized loop.
# Keys not listed take their defaults (configs/default.yaml).

fusion:
  voxel_size: 0.02
localize:
  stop_tol: 0.01  # deployed under the (1 cm, 2x) rule of §8.2, chosen on 500 training-bank episodes
env:
  success_radius: 0.02  # pay only fixes within 2 cm: the policy must buy aperture for accuracy
train:
  num_envs: 1024
  iterations: 12000  # 12.3 million env-steps; the bar holds from 7500-9500 (docs/benchmarks/train_to_bar_h200_lr01_12000*.json)
  updates_per_iteration: 8
  batch_size: 256
  buffer_size: 500000
  min_buffer: 20000
  target_update_interval: 50
  learning_rate: 0.0005
  final_lr_fraction: 0.1  # cosine-decayed to 5e-5 over the 96,000 gradient steps (constant: the bar held from 124-129 s, or never)
  eps_decay_fraction: 0.6
  eval_episodes: 128
  log_interval: 100
  checkpoint_interval: 1000
  stop_tol: 0.02  # trained under the stricter (2 cm, 3x) rule: episodes run past the deployed stop,
  stop_consecutive: 3  # so the policy learns moves that keep buying aperture (checkpoints/README.md)
