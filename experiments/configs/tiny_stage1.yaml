# Toy Stage I run in the built-in world: seconds per step on a laptop CPU (tests, smoke runs).
stage: stage1
seed: 0
model: {input_size: 16, patch_size: 2, in_channels: 3, hidden_size: 64, depth: 2, num_heads: 4, context_size: 2}
tokenizer: {kind: pixel, pool: 2}
data:
  source: sim
  image_size: 32
  goals_per_obs: 2
  min_goal_offset: -8
  max_goal_offset: 8
  len_traj_pred: 8
  num_workers: 0
  sim: {seed: 0, num_traj: 4, traj_len: 40}
train: {batch_size: 4, steps: 20, lr: 3.0e-4, clip_norm: 10.0, ema_decay: 0.99}
log: {every: 1, sample_every: 0, ckpt_every: 10}
