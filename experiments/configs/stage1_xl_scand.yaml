# Stage I as in the paper / NWM: CDiT-XL/2, 4 context frames, SD-VAE latents of 224×224 frames,
# AdamW lr 6e-5, batch 12 observations × 4 goals, goals within ±64 frames (16 s at 4 Hz).
# Set data.root to an NWM-format dataset (e.g. `mwm data ingest` of SCAND bags) and tokenizer.vae_path
# to a diffusers sd-vae-ft-ema folder. On an accelerator: model.dtype bfloat16, train.devices 0 (all).
stage: stage1
seed: 0
model: {preset: CDiT-XL/2, context_size: 4, dtype: bfloat16}
init: null            # or {nwm: /path/to/cdit_xl_100000.pth.tar, which: ema} to continue NWM's training
tokenizer: {kind: vae, vae_path: /path/to/sd-vae-ft-ema}
data: {source: nwm, root: /data/scand, split: train, dataset: scand, image_size: 224, goals_per_obs: 4,
       min_goal_offset: -64, max_goal_offset: 64, len_traj_pred: 64, num_workers: 8, on_bad: skip}
train: {batch_size: 12, steps: 100000, lr: 6.0e-5, weight_decay: 0.0, clip_norm: 10.0, ema_decay: 0.9999, devices: 0}
log: {every: 50, sample_every: 2000, ckpt_every: 2000}
