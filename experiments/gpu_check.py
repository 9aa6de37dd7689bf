"""A prepared accelerator check, one table: CDiT parity in bf16 against float32 (both against
NWM's fixture output), CDiT-XL/2 forward throughput, one XL Stage I and one ACC + ICSD step, and
a Table-III-size plan (120 samples × 3 repeats × 8 steps, DDIM 5, CDiT-XL/2 + SD-VAE shapes).

    python experiments/gpu_check.py            # on a GPU (bf16 compute for the XL rows)
    python experiments/gpu_check.py --quick    # tiny shapes on the CPU: a smoke run (the test suite runs it)

Weights are random except in the parity rows (the fixture checkpoint); only shapes matter for time.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# `python experiments/gpu_check.py` puts experiments/ on sys.path, not the repository root
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import bench_cdit, bench_plan, bench_train  # noqa: E402
from mwmjax import cdit  # noqa: E402
from mwmjax.checkpoints.nwm import load_nwm  # noqa: E402
from mwmjax.diffusion import SamplerConfig  # noqa: E402
from mwmjax.model import WorldModel  # noqa: E402
from mwmjax.planning.cem import CEMConfig, Planner  # noqa: E402
from mwmjax.planning.rollout import model_image_hw  # noqa: E402
from mwmjax.planning.scorers import LPIPSScorer  # noqa: E402
from mwmjax.tokenizer import pixel_tokenizer  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"
CHECKS = ("parity", "forward", "train", "plan")


def parity(fixtures: Path = FIXTURES) -> list[tuple]:
    """CDiT of the fixture checkpoint in float32 and bfloat16 against NWM's cdit_io.npz output."""
    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)
    io = np.load(fixtures / "cdit_io.npz")
    nhwc = lambda a: np.moveaxis(a, -3, -1)
    args = (nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"])
    want = nhwc(io["out"])
    rows = []
    for dtype in ("float32", "bfloat16"):
        c = cdit.CDiTConfig(**{**cfg.to_dict(), "dtype": dtype})
        out = np.asarray(jax.jit(cdit.apply, static_argnums=1)(params, c, *args))
        err = np.abs(out - want)
        rows.append(("CDiT parity vs NWM (cdit_io.npz)", dtype,
                     f"max abs err {err.max():.2e}, rel L2 {np.linalg.norm(out - want) / np.linalg.norm(want):.2e}", ""))
    return rows


def throughput(name: str, cfg: cdit.CDiTConfig, batch: int) -> tuple:
    compile_s, sps, gflops = bench_cdit.bench_cfg(cfg, batch)
    return (f"{name} forward", f"batch {batch}, {cfg.dtype}", f"{sps:.1f} samples/s, {gflops:.0f} GFLOP/s",
            f"{compile_s:.1f}")


def train_steps(name: str, cfg: cdit.CDiTConfig, b: int, g: int, acc_b: int, n_future: int, img: int,
                steps: int) -> list[tuple]:
    return [(f"{name} {step}", f"batch {batch}", f"{sps:.3f} steps/s, peak {peak:.0f} MiB", f"{c:.1f}")
            for _, step, batch, c, sps, peak in bench_train.bench(name, cfg, b, g, acc_b, n_future, img, steps)]


def plan(wm: WorldModel, name: str, samples: int, repeats: int, len_traj: int, chunk: int) -> tuple:
    cfg = CEMConfig(num_samples=samples, topk=min(5, samples), iterations=1, repeats=repeats, aggregate="best",
                    len_traj=len_traj, sampler=SamplerConfig.parse("ddim5"), chunk=chunk)
    h, w = model_image_hw(wm)
    rng = np.random.default_rng(0)
    s, c = wm.cfg.input_size, wm.cfg.in_channels
    ctx = jnp.asarray(rng.normal(size=(1, wm.cfg.context_size, s, s, c)), jnp.float32)
    goal = jnp.asarray(rng.uniform(-1, 1, (1, h, w, 3)), jnp.float32)
    planner = Planner(wm, cfg, LPIPSScorer(bench_plan.random_lpips()), ctx, goal)
    jax.block_until_ready(planner(wm, ctx, goal, jax.random.PRNGKey(0)).deltas)
    t0 = time.perf_counter()
    jax.block_until_ready(planner(wm, ctx, goal, jax.random.PRNGKey(1)).deltas)
    sec = time.perf_counter() - t0
    return (f"CEM plan, {name}", f"{samples}×{repeats}×{len_traj}, DDIM 5", f"{sec:.2f} s per plan", f"{planner.compile_s:.1f}")


def main(argv=None) -> list[tuple]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny shapes, meant for the CPU")
    ap.add_argument("--dtype", default="bfloat16", help="compute dtype of the XL rows")
    ap.add_argument("--batch", type=int, default=32, help="CDiT-XL/2 forward batch")
    ap.add_argument("--chunk", type=int, default=120, help="candidates per model call in the plan")
    ap.add_argument("--only", nargs="+", choices=CHECKS, default=list(CHECKS), help="run only these checks")
    a = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {len(jax.devices())} device(s); jax {jax.__version__}\n")
    if not a.quick and dev.platform == "cpu":
        print("warning: no accelerator; the XL rows take hours on a CPU (use --quick for a smoke run)")
    rows = parity() if "parity" in a.only else []
    if a.quick:
        # 32×32 frames: the smallest LPIPS-AlexNet takes (its third max-pool needs a 3×3 map)
        model = cdit.CDiTConfig(input_size=16, in_channels=12, hidden_size=32, depth=1, num_heads=2, context_size=4)
        name, train_shapes, forward_batch = "tiny CDiT (h32 d1)", (2, 2, 1, 2, 32, 1), 2
    else:
        model = cdit.CDiTConfig.preset("CDiT-XL/2", dtype=a.dtype)
        name, train_shapes, forward_batch = "CDiT-XL/2", (12, 4, 2, 8, 56, 3), a.batch
    if "forward" in a.only:
        rows.append(throughput(name, model, forward_batch))
    if "train" in a.only:  # a pixel tokenizer (12 channels = 3 × 2 × 2 space-to-depth) over the model's latent grid
        *shapes, steps = train_shapes
        rows += train_steps(name, dataclasses.replace(model, in_channels=12), *shapes, steps=steps)
    if "plan" in a.only:
        if a.quick:
            tree = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), model))
            wm = WorldModel(bench_plan._random_tree(tree, 0), model, {}, pixel_tokenizer(space_to_depth=2), "scand")
            rows.append(plan(wm, f"{name}, 32×32 px", 4, 2, 2, 0))
        else:
            rows.append(plan(bench_plan.vae_model("CDiT-XL/2", a.dtype), "CDiT-XL/2 + SD-VAE 224", 120, 3, 8, a.chunk))
    print("| check | setting | result | compile s |")
    print("|---|---|---|---:|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return rows


if __name__ == "__main__":
    main()
