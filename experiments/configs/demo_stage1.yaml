# Stage I of `mwm demo`: a small CDiT on 64×64 frames of the built-in world, pixel tokenizer.
# Shipped result: mwmjax/assets/demo/stage1.safetensors (see its README for the command and seed).
stage: stage1
seed: 0
model: {input_size: 16, patch_size: 2, in_channels: 48, hidden_size: 128, depth: 6, num_heads: 4, context_size: 4}
tokenizer: {kind: pixel, space_to_depth: 4}
data:
  source: sim
  dataset: sim
  image_size: 64
  goals_per_obs: 4
  min_goal_offset: -16
  max_goal_offset: 16
  len_traj_pred: 16
  num_workers: 2
  sim: {seed: 0, num_traj: 64, traj_len: 128}
train: {batch_size: 8, steps: 1500, lr: 3.0e-4, weight_decay: 0.0, clip_norm: 10.0, warmup: 100,
        lr_schedule: warmup_cosine, ema_decay: 0.995}
log: {every: 10, sample_every: 500, ckpt_every: 250}
