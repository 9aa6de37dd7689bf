# Stage II of `mwm demo`: ACC + ICSD post-training (LoRA on every adaLN modulation) of the demo's
# Stage I model, trained for 5-step DDIM (ICSD's state) and truncated over the default subset
# {100, …, 900} (acc.subset: reference), LPIPS loss, 8-frame rollouts in a 16-frame window.
stage: acc
seed: 1
init: {world_model: runs/demo/stage1/model.safetensors}
data:
  source: sim
  dataset: sim
  image_size: 32
  num_future: 8
  window: 16
  num_workers: 2
  sim: {seed: 0, num_traj: 64, traj_len: 128}
acc:
  batch_size: 4
  steps: 400
  lr: 1.0e-4
  clip_norm: 10.0
  train_steps: 5
  context_state: ic
  loss: lpips
  lora: {r: 16, alpha: 4, dropout: 0.1}   # α/r = 0.25 as the paper's r 64 α 16
lpips: {net: alex}
log: {every: 5, sample_every: 100, ckpt_every: 50}
