# A CPU-sized ACC + ICSD run on top of small_cpu_stage1.yaml's model.
stage: acc
seed: 1
init: {world_model: runs/small_cpu_stage1/model.safetensors}
data: {source: sim, dataset: sim, image_size: 32, num_future: 8, window: 16, num_workers: 2,
       sim: {seed: 0, num_traj: 32, traj_len: 96}}
acc: {batch_size: 2, steps: 100, lr: 2.0e-4, clip_norm: 10.0, train_steps: 5, context_state: ic, loss: lpips,
      lora: {r: 16, alpha: 16, dropout: 0.1}}
lpips: {net: alex}
log: {every: 5, sample_every: 50, ckpt_every: 50}
