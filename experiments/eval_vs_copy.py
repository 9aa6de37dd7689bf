"""A trained world model against copy-last-frame and the mean frame, on held-out rollouts.

The protocol of `mwm demo` and docs/world64.md: 1-fps rollouts on held-out trajectories of the
run config's built-in world (test split: another operator seed), every row on the same samples
with the same noise, each model row's paired difference to copy-last with a 95 % t-interval.

    python experiments/eval_vs_copy.py CONFIG MODEL OUT [--samplers ddim25,ddim5] [--samples 64]

CONFIG: the training run config (its `data:` names the world); MODEL: a `model.safetensors`, or
a Stage I run folder, whose `checkpoint.safetensors` is read for its EMA weights (to evaluate a
run while it trains); OUT: a folder for `rollout.json`, `rollout.md` and the strips.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from mwmjax import checkpoints  # noqa: E402
from mwmjax import evaluate as E  # noqa: E402
from mwmjax.diffusion import SamplerConfig  # noqa: E402
from mwmjax.errors import MWMError  # noqa: E402
from mwmjax.model import WorldModel, load_model  # noqa: E402
from mwmjax.tokenizer import resolve_tokenizer  # noqa: E402
from mwmjax.train import config as C  # noqa: E402


def world_model(path) -> tuple[WorldModel, str]:
    """A model file, or the EMA weights in a Stage I run folder's checkpoint -> (model, what)."""
    path = Path(path)
    if not path.is_dir():
        return load_model(path)[0], str(path)
    tree, meta = checkpoints.load_tree(path / "checkpoint.safetensors")
    if meta.get("stage") != "stage1":
        raise MWMError(f"{path} holds a {meta.get('stage')!r} checkpoint; pass a Stage I run folder or a model file")
    rc = C.load_config(meta["config"])
    tok_params, tok_cfg = resolve_tokenizer(rc.tokenizer)
    ema = jax.tree_util.tree_map(jnp.asarray, tree["state"]["ema"])
    return WorldModel(ema, rc.model, tok_params, tok_cfg, C.dataset_spec(rc.data)), f"{path} (EMA at step {meta['step']})"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config")
    ap.add_argument("model")
    ap.add_argument("out")
    ap.add_argument("--samplers", default="ddim25,ddim5")
    ap.add_argument("--samples", type=int, default=64, help="held-out rollouts (demo: 64)")
    ap.add_argument("--test-traj", type=int, default=None,
                    help="held-out trajectories to record (default: the config's test split); with as many "
                         "as --samples, every rollout comes from its own trajectory (independent samples)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--context", default="pixel", choices=("latent", "pixel"))
    ap.add_argument("--actions", default="relative", choices=("nwm", "relative"))
    ap.add_argument("--horizons", default="1,2,4,8,16", help="seconds")
    ap.add_argument("--num-future", type=int, default=64, help="frames rolled out (64 = 16 s at 4 Hz)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    cfg = C.load_config(a.config)
    test_ds, _ = C.dataset(cfg.data, "test", num_traj=a.test_traj)
    wm, what = world_model(a.model)
    print(f"evaluating {what}")
    lp = cfg.lpips.load()
    ev = E.RolloutEvalConfig(samplers=tuple(map(SamplerConfig.parse, a.samplers.split(","))), modes=("rollout",),
                             rollout_fps=(1,),
                             horizons_s=tuple(float(h) for h in a.horizons.split(",")), num_future=a.num_future,
                             batch_size=a.batch_size, max_samples=a.samples, seed=a.seed, strips=3,
                             context=a.context, actions=a.actions)
    res = E.eval_rollout(wm, test_ds, ev, lpips=lp, out_dir=Path(a.out))
    print((Path(a.out) / "rollout.md").read_text())
    return res


if __name__ == "__main__":
    main()
