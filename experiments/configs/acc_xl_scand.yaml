# Stage II as in the paper: ACC + ICSD on the frozen CDiT-XL/2, LoRA r 64 α 16 dropout 0.1 on every
# adaLN modulation, 1.5k steps, lr 2e-4, batch 2, 8-frame self-rollouts, grad clip 10, trained for
# DDIM 5 (ICSD's state), truncated over the default subset {100, …, 900} (acc.subset: reference).
stage: acc
seed: 0
model: {preset: CDiT-XL/2, context_size: 4, dtype: bfloat16}
init: {nwm: /path/to/cdit_xl_100000.pth.tar, which: ema}   # or {world_model: runs/stage1_xl/model.safetensors}
tokenizer: {kind: vae, vae_path: /path/to/sd-vae-ft-ema}
data: {source: nwm, root: /data/scand, split: train, dataset: scand, image_size: 224, num_future: 8, window: 16,
       num_workers: 4, on_bad: skip}
acc: {batch_size: 2, steps: 1500, lr: 2.0e-4, clip_norm: 10.0, train_steps: 5, context_state: ic, loss: lpips, devices: 0,
      lora: {r: 64, alpha: 16, dropout: 0.1, target_modules: [adaLN_modulation.1]}}
lpips: {net: alex}
log: {every: 10, sample_every: 250, ckpt_every: 250}
