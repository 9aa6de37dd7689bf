"""The README's figures, from the shipped world64 models, with the protocols that measured them.

    python experiments/docs_figures.py [--out runs/docs_figures] [--only demo|world64]

- demo: `mwm demo`'s MWM · DDIM 5 row (`demo.run.evaluate_row` with `DemoSettings()`: 256 held-out
  rollouts, 6 planning episodes, 32 navigation episodes), so its figures show the samples and
  episodes of the demo's report -> docs/demo_rollout.png, docs/demo_nav_map.png,
  docs/demo_cem_candidates.png (navigation episode 1's first plan).
- world64: Stage I with DDIM 25 on docs/world64.md's 64-rollout run up to 16 s (the config's 64
  test trajectories, 1-fps steps, pixel context, Stage I's action meaning), with videos ->
  docs/world64_stage1_rollout.png and docs/world64_stage1_rollout.mp4 (its first sample).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mwmjax import evaluate as E  # noqa: E402
from mwmjax.demo.run import DemoSettings, evaluate_row, shipped_models  # noqa: E402
from mwmjax.diffusion import SamplerConfig  # noqa: E402
from mwmjax.sim.world import WorldConfig, make_world  # noqa: E402
from mwmjax.train.config import dataset  # noqa: E402

DOCS = ROOT / "docs"


def demo_figures(out: Path) -> None:
    st = DemoSettings()
    s1cfg, acc_cfg = st.configs()
    models = shipped_models()
    test_ds, _ = dataset(s1cfg.data, "test", num_traj=st.test_traj)
    world = make_world(s1cfg.data.sim.world, WorldConfig())
    evaluate_row(models["MWM"], SamplerConfig("ddim", 5), test_ds, world, acc_cfg.lpips.load(), st, out,
                 navigate=True, model_name="MWM")
    for src, dst in (("rollout_ddim_5_rollout_1fps.png", "demo_rollout.png"), ("nav_map_0.png", "demo_nav_map.png"),
                     ("nav_candidates_0.png", "demo_cem_candidates.png")):
        shutil.copyfile(out / src, DOCS / dst)


def world64_figures(out: Path) -> None:
    s1cfg, _ = DemoSettings().configs()
    wm = shipped_models()["Stage I"]
    test_ds, _ = dataset(s1cfg.data, "test")
    cfg = E.RolloutEvalConfig(samplers=(SamplerConfig("ddim", 25),), modes=("rollout",), rollout_fps=(1,),
                              horizons_s=(1, 2, 4, 8, 16),
                              num_future=64, batch_size=16, max_samples=64, strips=3, context="pixel",
                              actions="relative", video=True)
    E.eval_rollout(wm, test_ds, cfg, lpips=s1cfg.lpips.load(), out_dir=out, model_name="Stage I (world64)")
    shutil.copyfile(out / "rollout_ddim_25_rollout_1fps.png", DOCS / "world64_stage1_rollout.png")
    shutil.copyfile(out / "rollout_ddim_25_rollout_1fps_0.mp4", DOCS / "world64_stage1_rollout.mp4")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="runs/docs_figures")
    ap.add_argument("--only", choices=("demo", "world64"), default=None)
    a = ap.parse_args(argv)
    for name, fn in (("demo", demo_figures), ("world64", world64_figures)):
        if a.only in (None, name):
            t0 = time.perf_counter()
            d = Path(a.out) / name
            d.mkdir(parents=True, exist_ok=True)
            fn(d)
            print(f"{name}: {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
