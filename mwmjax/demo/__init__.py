"""`mwm demo`: the paper's comparison in miniature, in the built-in world, on a CPU.

The rows, all measured in one run on held-out trajectories of the built-in world: Stage I at
DDIM 25 and, for each step count K of the few-step regime, Stage I at DDIM K and MWM-K (Stage I +
ACC + ICSD post-trained for K-step inference), beside the copy-last-frame and mean-frame baselines
on the same samples: rollout LPIPS and PSNR at 1, 2, 4, 8 and 16 s (NWM's 1-fps rollout
protocol), open- and closed-loop image-goal navigation with the chosen actions executed by the
simulated robot, planning ATE/RPE and milliseconds per plan call. Every claim is a paired test on
the same samples, Holm-corrected over the family (`claims`).

Models: by default the 64x64 latent world model shipped in `mwmjax/assets/world64/` (Stage I and
its ACC + ICSD adapter, trained by this project's own pipeline from `mwmjax/configs/world64_*.yaml`;
the manifest beside them holds the commands); `retrain=True` rebuilds them from nothing (tokenizer,
Stage I, ACC); `quick=True` runs the whole pipeline at toy size on the pixel tokenizer.

The package, one job per module: `run` trains or loads the models, evaluates every row and the
ablations and writes the report (`run_demo`); `claims` decides the paper's claims from the
per-sample numbers (`decide`, `claims`); `report` writes report.md (`report_markdown`).
"""
