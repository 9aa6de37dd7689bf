# Stage I world model of the built-in world at 64x64 on the project's own VAE latents (8x8x4,
# from world64_vae.yaml), pre-encoded once (data.latents). CDiT width 256, depth 8, patch 2
# (16 tokens per frame, 14.7 M parameters); goals 1..8 frames ahead (up to 2 s at 4 Hz, covering
# the 1-fps rollout stride of 4).
#   mwm train stage1 --config experiments/configs/world64_stage1_w256.yaml --out runs/world64_stage1_w256
# Superseded by mwmjax/configs/world64_stage1.yaml (width 192, the shipped model); kept for its measured result
# (docs/world64.md): after these 3000 steps it still lost to copy-last at 1 s.
stage: stage1
seed: 0
model: {input_size: 8, patch_size: 2, in_channels: 4, hidden_size: 256, depth: 8, num_heads: 4, context_size: 4}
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
  steps: 3000
  lr: 3.0e-4
  warmup: 200
  lr_schedule: warmup_cosine
  ema_decay: 0.998
  clip_norm: 1.0
log: {every: 50, sample_every: 500, ckpt_every: 250, sample_steps: 25}
