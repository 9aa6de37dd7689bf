"""`mwm demo`: the paper's comparison in miniature, in the built-in world, on a CPU.

Three model rows, all measured in this run on held-out trajectories of the built-in world:
  Stage I, DDIM 25 · Stage I, DDIM 5 (the NWM-style baseline) · Stage I + ACC + ICSD, DDIM 5 (MWM)
beside the copy-last-frame and mean-frame baselines on the same samples, with rollout LPIPS and
PSNR at 1, 2 and 4 s (NWM's 1-fps rollout protocol), open- and closed-loop image-goal navigation
with the chosen actions executed by the simulated robot (SR with a Wilson interval, NE,
collisions), planning ATE/RPE (NWM's Table III protocol on the held-out split) and milliseconds
per plan. Every claim is a paired difference with a 95 % t-interval (`claims`).

Models: by default the 64x64 latent world model shipped in `mwmjax/assets/world64/` (Stage I and
its ACC + ICSD adapter, trained by this project's own pipeline from `mwmjax/configs/world64_*.yaml`;
the manifest beside them holds the commands); `retrain=True` rebuilds them from nothing (tokenizer,
Stage I, ACC); `quick=True` runs the whole pipeline at toy size on the pixel tokenizer.

The package, one job per module: `run` trains or loads the models, evaluates every row and the
ablations and writes the report (`run_demo`); `claims` decides the paper's claims from the
per-sample numbers (`decide`, `claims`); `report` writes report.md (`report_markdown`).
"""
