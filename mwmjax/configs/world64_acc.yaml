# Stage II (ACC + ICSD) of the built-in world's shipped 64x64 latent world model
# (mwmjax/assets/world64/stage1.safetensors, from world64_stage1.yaml; run from the repository root):
# LoRA on every adaLN modulation (alpha/r = 0.25 as the paper's r 64 alpha 16), the paper's LPIPS
# loss on the clipped VAE decode, MWM's truncation subset, 8 one-second steps (a stride of 4 frames
# at 4 Hz, Stage I's relative action meaning) in a 40-frame window.
#   mwm train acc --config world64_acc --out runs/world64_acc
stage: acc
seed: 1
init: {world_model: mwmjax/assets/world64/stage1.safetensors}
# no tokenizer section: ACC from a model file encodes and decodes with the tokenizer embedded in it
data:
  source: sim
  dataset: sim
  image_size: 64
  latents: runs/world64_acc_latents.npz  # its own file: its cache tag (the model's float16 tokenizer, these data settings) differs from Stage I's
  gap: 4
  num_future: 8
  window: 40
  acc_actions: relative
  num_workers: 2
  sim: {seed: 0, num_traj: 256, traj_len: 128}
acc:
  batch_size: 4
  steps: 600
  lr: 1.0e-4
  clip_norm: 10.0
  train_steps: 5
  context_state: ic
  loss: lpips
  lora: {r: 16, alpha: 4, dropout: 0.1}
lpips: {net: alex}
log: {every: 10, sample_every: 100, ckpt_every: 50}
