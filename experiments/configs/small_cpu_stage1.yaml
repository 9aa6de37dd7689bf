# A CPU-sized Stage I in the built-in world (minutes per hundred steps on a laptop).
stage: stage1
seed: 0
model: {input_size: 16, patch_size: 2, in_channels: 12, hidden_size: 128, depth: 4, num_heads: 4, context_size: 4}
tokenizer: {kind: pixel, space_to_depth: 2}
data: {source: sim, dataset: sim, image_size: 32, goals_per_obs: 4, min_goal_offset: -16, max_goal_offset: 16,
       len_traj_pred: 16, num_workers: 2, sim: {seed: 0, num_traj: 32, traj_len: 96}}
train: {batch_size: 8, steps: 500, lr: 3.0e-4, clip_norm: 10.0, warmup: 50, lr_schedule: warmup_cosine, ema_decay: 0.995}
log: {every: 10, sample_every: 100, ckpt_every: 100}
