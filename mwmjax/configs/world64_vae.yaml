# Phase 2: whole 64x64 frames, L1 + LPIPS (pretrained AlexNet) + KL 1e-6 (SD's first-stage
# objective without its discriminator), continuing from phase 1. Writes runs/vae/vae (a diffusers
# AutoencoderKL folder with the fitted latent shift and scale) and runs/vae/vae_eval.json.
#   mwm train vae --config world64_vae --out runs/vae --steps 1200
# The tokenizer the world64 models use was stopped at step 1200 of this 2500-step schedule
# (`--steps 1200`; held-out PSNR 23.2 dB, LPIPS 0.080): the command above makes exactly it.
stage: vae
seed: 1
data:
  source: sim
  dataset: sim
  image_size: 64
  num_workers: 2
  sim: {seed: 0, num_traj: 256, traj_len: 128}
vae:
  init: runs/vae_crops/vae
  batch_size: 8
  steps: 2500
  lr: 3.0e-4
  warmup: 50
  l1_weight: 1.0
  lpips_weight: 1.0
  kl_weight: 1.0e-6
lpips: {net: alex}
log: {every: 20, sample_every: 250, ckpt_every: 250}
