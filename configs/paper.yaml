# Every constant that RFusion (SenSys 2021) states, with the section it comes from.
# Keys not listed here take their defaults (rfusion_jax/config/).

workspace:
  lower: [-0.35, -0.5, 0.0]      # §7: workspace 0.7 m x 1 m x 0.3 m atop the table
  upper: [0.35, 0.5, 0.3]
rf:
  delta: 0.035                   # §3, fn. 1: δ = 3.5 cm, 90th percentile of round-trip error
  snr_threshold_db: 3.0          # §4.3, §6.1: readings below 3 dB SNR are discarded
fusion:
  k: 4                           # §3, fn. 2: k = 4 clusters
localize:
  stop_tol: 0.04                 # §8.2: stopping criterion (4 cm, 2x)
  stop_consecutive: 2
reward:
  zeta: 5.0                      # §4.2, fn. 5: ζ = 5, β = 1, η = 0.1
  beta: 1.0
  eta: 0.1
env:
  action_grid: [0.4, 0.6, 0.05]  # §4.2: 40 cm x 60 cm x 5 cm grid centred at the wrist
  action_steps: [0.1, 0.15, 0.025]  # fn. 6: steps 10, 15, 2.5 cm (5 x 5 x 3 = 75 actions)
grasp:
  attention_radius: 0.05         # §6.3: 5 cm circular attention mask
train:
  gamma: 0.9                     # §6.3: discount factor 0.9
  buffer_size: 1500              # §6.3: buffer size and minimum buffer size 1500
  min_buffer: 1500
  batch_size: 128                # §6.3: batch size 128
  iterations: 11000              # §6.3: 11000 iterations
