"""CEM planning benchmark: one plan of the paper's Table III setting (120 samples × 3 repeats,
1 iteration, 8 steps, −LPIPS score) with DDIM 5 and DDIM 25, compile time separately.

    python experiments/bench_plan.py                 # small CPU config (random weights)
    python experiments/bench_plan.py --xl --chunk 120   # CDiT-XL/2 shapes with the SD-VAE decoder
                                                        # (random weights; needs an accelerator)

Weights are random: only the shapes matter for time. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit
from mwmjax import lpips as L
from mwmjax import plan as P
from mwmjax.model import SamplerConfig, WorldModel
from mwmjax.tokenizer import TokenizerConfig, pixel_tokenizer


def _random_tree(shapes, seed: int, std: float = 0.02):
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0, std, s.shape), jnp.float32), shapes)


def small_model() -> WorldModel:
    """CDiT (input 8, hidden 64, depth 2) over 32×32 pixel images (2×2 pool, 2× space-to-depth)."""
    cfg = cdit.CDiTConfig(input_size=8, patch_size=2, in_channels=12, hidden_size=64, depth=2, num_heads=4, context_size=4)
    params = _random_tree(jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg)), 0, 0.05)
    return WorldModel(params, cfg, {}, pixel_tokenizer(space_to_depth=2, pool=2), "scand")


def xl_model(dtype: str) -> WorldModel:
    """CDiT-XL/2 on 28×28×4 latents with the SD-VAE (224×224 images), random weights."""
    from mwmjax import vae

    cfg = cdit.CDiTConfig.preset("CDiT-XL/2", dtype=dtype)
    params = _random_tree(jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg)), 0)
    vcfg = vae.VAEConfig()
    vparams = _random_tree(jax.eval_shape(lambda: vae.init_vae(jax.random.PRNGKey(0), vcfg)), 1)
    return WorldModel(params, cfg, vparams, TokenizerConfig(kind="vae", vae=vcfg), "scand")


def random_lpips():
    shapes = jax.eval_shape(lambda: L.init_lpips(jax.random.PRNGKey(0), L.LPIPSConfig()))
    return _random_tree(shapes, 2, 0.05)


def bench(wm: WorldModel, sampler: str, chunk: int, repeats_timing: int, episodes: int) -> dict:
    cfg = P.CEMConfig(num_samples=120, topk=5, iterations=1, repeats=3, aggregate="best", len_traj=8,
                      sampler=SamplerConfig.parse(sampler), chunk=chunk)
    h, w = P.model_image_hw(wm)
    rng = np.random.default_rng(0)
    ctx = jnp.asarray(rng.normal(size=(episodes, wm.cfg.context_size, wm.cfg.input_size, wm.cfg.input_size,
                                       wm.cfg.in_channels)), jnp.float32)
    goal = jnp.asarray(rng.uniform(-1, 1, (episodes, h, w, 3)), jnp.float32)
    planner = P.Planner(wm, cfg, P.LPIPSScorer(random_lpips()), ctx, goal)
    jax.block_until_ready(planner(wm, ctx, goal, jax.random.PRNGKey(0)).deltas)  # first run (allocations)
    times = []
    for i in range(repeats_timing):
        t0 = time.perf_counter()
        jax.block_until_ready(planner(wm, ctx, goal, jax.random.PRNGKey(i + 1)).deltas)
        times.append(time.perf_counter() - t0)
    forwards = cfg.candidates * cfg.len_traj * cfg.sampler.steps + cfg.len_traj * cfg.sampler.steps  # + final rollout
    return {"compile_s": planner.compile_s, "s_per_plan": float(np.median(times)), "forwards": forwards * episodes}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samplers", nargs="+", default=["ddim5", "ddim25"])
    ap.add_argument("--xl", action="store_true", help="CDiT-XL/2 + SD-VAE shapes (an accelerator is advisable)")
    ap.add_argument("--dtype", default="float32", help="CDiT compute dtype for --xl (bfloat16 on GPUs)")
    ap.add_argument("--chunk", type=int, default=0, help="candidates per model call (XL: e.g. 120)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--timing-repeats", type=int, default=2)
    a = ap.parse_args()
    if a.xl and jax.default_backend() == "cpu":
        print("warning: --xl on the CPU takes very long (a DDIM 5 plan is ~20k XL forward passes)")
    wm = xl_model(a.dtype) if a.xl else small_model()
    name = f"CDiT-XL/2 + SD-VAE, {a.dtype}" if a.xl else "small (CDiT h64 d2, 32×32 pixels)"
    dev = jax.devices()[0]
    print(f"backend: {jax.default_backend()} ({dev.device_kind}), {len(jax.devices())} device(s); "
          f"jax {jax.__version__}; episodes per plan {a.episodes}; chunk {a.chunk or 'all'}\n")
    print("| model | sampler | CDiT rows per plan | compile (s) | time per plan (s) | rows / s |")
    print("|---|---|---|---|---|---|")
    for s in a.samplers:
        r = bench(wm, s, a.chunk, a.timing_repeats, a.episodes)
        print(f"| {name} | {SamplerConfig.parse(s).name} | {r['forwards']} | {r['compile_s']:.1f} | "
              f"{r['s_per_plan']:.3f} | {r['forwards'] / r['s_per_plan']:.0f} |", flush=True)
    print("\nCEM: 120 samples × 3 repeats (best), 1 iteration, 8 steps, −LPIPS (AlexNet) of the decoded terminal "
          "frame, plus the final rollout of the plan; random weights.")


if __name__ == "__main__":
    main()
