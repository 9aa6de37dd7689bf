# The shipped 64x64 Stage I world model of the built-in world (mwmjax/assets/world64/stage1.safetensors):
# experiments/configs/world64_stage1_w256.yaml at width 192 (8.3 M parameters) for 12000 steps. The width-256 model
# had not yet learnt to use its context after 3000 steps (65 min in an earlier
# session); this one takes 4x the updates (2.5 steps/s on 2 cores: 74 min with encoding the data).
# Data, goals and optimiser are the same. Results: docs/world64.md.
#   mwm train stage1 --config world64_stage1 --out runs/world64_stage1
stage: stage1
seed: 0
model: {input_size: 8, patch_size: 2, in_channels: 4, hidden_size: 192, depth: 8, num_heads: 4, context_size: 4}
tokenizer: {kind: vae, vae_path: runs/vae/vae}
data:
  source: sim
  dataset: sim
  image_size: 64
  latents: runs/world64_latents.npz
  goals_per_obs: 1
  min_goal_offset: 1
  max_goal_offset: 8
  len_traj_pred: 8
  num_workers: 2
  sim: {seed: 0, num_traj: 256, traj_len: 128}
train:
  batch_size: 32
  steps: 12000
  lr: 3.0e-4
  warmup: 200
  lr_schedule: warmup_cosine
  ema_decay: 0.998
  clip_norm: 1.0
log: {every: 50, sample_every: 500, ckpt_every: 250, sample_steps: 25}
