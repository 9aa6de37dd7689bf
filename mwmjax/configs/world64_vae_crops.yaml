# Phase 1 of the built-in world's SD-VAE-architecture tokenizer (64x64 frames, 8x downsampling to
# 8x8x4 latents): L1 only on random 32x32 crops, cheap enough to get the colours and layout right.
#   mwm train vae --config world64_vae_crops --out runs/vae_crops
stage: vae
seed: 0
data:
  source: sim
  dataset: sim
  image_size: 64
  num_workers: 2
  sim: {seed: 0, num_traj: 256, traj_len: 128}
vae:
  arch: {block_out_channels: [16, 32, 64, 64], layers_per_block: 1, norm_num_groups: 8, latent_channels: 4}
  batch_size: 32
  crop: 32
  steps: 800
  lr: 5.0e-4
  warmup: 50
  l1_weight: 1.0
  lpips_weight: 0.0
  kl_weight: 1.0e-6
log: {every: 20, sample_every: 200, ckpt_every: 200}
