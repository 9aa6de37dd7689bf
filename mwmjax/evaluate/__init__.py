"""The evaluation programs as library functions, and their reports (one module each:
`rollout`, `planning`, `nav`; `figures` draws, `common` batches and tabulates).

- `eval_rollout`: the paper's Tables I–II protocol (NWM's) on an NWM-format split: 4 context
  frames, `num_future` frames at the data rate; *rollout* mode predicts autoregressively at
  `fps` frames per second (per-frame deltas summed over each stride, rel_t = stride / 128),
  *time* mode jumps to each horizon (rel_t = frames / 128); LPIPS, PSNR, SSIM (and FID with
  user-supplied Inception weights; DreamSim is reported unavailable) against the true frame at
  each horizon (1, 2, 4, 8, 16 s), per sampler; milliseconds per rollout; the copy-last-frame
  and mean-frame baselines on the same samples, and `paired` differences with 95 % intervals.
  Given K world models of one architecture it scores them at once (stacked parameters, one
  vmapped call per sampler and batch), each result as one model's.
- `eval_plan`: the paper's Table III protocol: CEM (120 samples, 1 iteration, 3 repeats scored by
  the best, 8 steps) towards the frame 8 ahead; ATE, RPE (translation), final position and yaw
  error as NWM computes them (positions in the dataset's spacing units).
- `eval_rank`: `planning.rank.rank` over each sample's true trajectory and N − 1 seeded perturbations of it;
  how often the truth ranks first against chance 1/N, with paired 95 % intervals.
- `eval_nav`: image-goal navigation in the built-in world with the chosen actions really
  executed by the simulated robot: open loop (plan once, execute all L steps) and closed loop
  (MPC with a shrinking horizon: execute `replan_every` steps, render what the robot sees,
  replan for the remaining steps); SR (Wilson 95 % interval), NE, collisions, time per plan.

Each writes `<name>.json` (every number), `<name>.md` (tables) and PNG figures to `out_dir`
(written to temporary names, then renamed), each titled with the model (`model_name`), sampler
and horizon: rollout strips (every context frame, truth, model and copy-last-frame rows, each
tile's LPIPS) and, with `RolloutEvalConfig.video`, MP4s of them; CEM candidates with their
scores named by the scorer and the executed plan marked; trajectory plots / top-down maps of the
true, planned and executed paths with a metre scale, the goal's success circle and the outcome.
Metrics come from `mwmjax.metrics`.
"""

from mwmjax.evaluate.common import lpips_fn, markdown_table, select_rows, slug
from mwmjax.evaluate.figures import (
    BLUE,
    GREEN,
    GREY,
    ORANGE,
    RED,
    Figure,
    candidates_figure,
    rollout_strip,
    rollout_video_frames,
    topdown_map,
    trajectory_plot,
    write_mp4,
    write_png,
)
from mwmjax.evaluate.nav import NavConfig, check_processes, eval_nav, execute, nav_episodes, nav_markdown
from mwmjax.evaluate.planning import eval_plan, plan_markdown, plan_metrics
from mwmjax.evaluate.ranking import RankEvalConfig, eval_rank, perturbed_candidates, rank_markdown, true_deltas
from mwmjax.evaluate.rollout import (
    BASELINES,
    HORIZONS_S,
    RolloutEvalConfig,
    eval_rollout,
    mean_frame,
    paired,
    rollout_markdown,
)
from mwmjax.files import jsonable, write_json, write_text

__all__ = [
    "BASELINES", "BLUE", "Figure", "GREEN", "GREY", "HORIZONS_S", "NavConfig", "ORANGE", "RED", "RankEvalConfig",
    "RolloutEvalConfig", "candidates_figure", "check_processes", "eval_nav", "eval_plan", "eval_rank", "eval_rollout",
    "execute", "jsonable", "lpips_fn", "markdown_table", "mean_frame", "nav_episodes",
    "nav_markdown", "paired", "perturbed_candidates", "plan_markdown", "plan_metrics", "rank_markdown",
    "rollout_markdown", "rollout_strip", "rollout_video_frames", "select_rows", "slug", "topdown_map",
    "trajectory_plot", "true_deltas", "write_json", "write_mp4", "write_png", "write_text",
]
