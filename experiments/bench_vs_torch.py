"""CDiT forward, ours against NWM's PyTorch CDiT, side by side in one process.

    pip install -e ".[bench]"                      # torch (CPU wheel), optional
    python experiments/bench_vs_torch.py           # S/2 and B/2 at batch 1 and 8
    python experiments/bench_vs_torch.py --full    # ... and batch 120
    python experiments/bench_vs_torch.py --quick   # tiny shapes, a smoke run
    python experiments/bench_vs_torch.py --dtype bfloat16                        # both in bf16 (torch: CPU autocast)
    python experiments/bench_vs_torch.py --dtype bfloat16 --torch-dtype float32  # ours bf16, torch float32

First the PyTorch model (experiments/torch_cdit.py) is proven equal to NWM's: it loads the
fixture checkpoint `tests/fixtures/cdit_nwm.pth.tar` by NWM's key names and must reproduce
`cdit_io.npz`; the script refuses to time it otherwise. Each timed model then runs the same random
weights in both frameworks (ours exported to torch by `checkpoints.nwm.from_params`), outputs
compared, and the two forwards are timed interleaved (ours, torch, ours, torch ...) so load from
other jobs hits both alike. Prints min and median ms per sample, the ratios torch/ours, and our
achieved GFLOP/s against a large `jnp.dot` measured in the same run (interleaved with the models).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit
from mwmjax.checkpoints.nwm import from_params, load_nwm

# `python experiments/bench_vs_torch.py` puts experiments/ on sys.path, not the repository root
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"
FIXTURE_CFG = dict(input_size=8, hidden_size=96, depth=2, num_heads=4)  # tests/fixtures/MANIFEST.json
INPUTS = ("x", "t", "y", "x_cond", "rel_t")


def _torch():
    try:
        import torch
    except ImportError as e:
        raise SystemExit('bench_vs_torch needs PyTorch: pip install -e ".[bench]"') from e
    return torch


def _nhwc(a):
    return np.moveaxis(a, -3, -1)


def check_parity(fixtures: Path = FIXTURES) -> float:
    """Max |torch − NWM| on cdit_io.npz; raises SystemExit unless both ours and the torch model
    match NWM's stored output (the tolerance of tests/test_cdit.py)."""
    torch = _torch()
    from experiments.torch_cdit import CDiT

    ck = torch.load(fixtures / "cdit_nwm.pth.tar", map_location="cpu", weights_only=False)  # a fixture we ship
    model = CDiT(**FIXTURE_CFG).eval()
    model.load_state_dict(ck["ema"], strict=True)
    io = dict(np.load(fixtures / "cdit_io.npz"))
    with torch.inference_mode():
        out_t = model(*(torch.from_numpy(io[k]) for k in INPUTS)).numpy()
    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=FIXTURE_CFG["num_heads"])
    out_j = np.asarray(jax.jit(cdit.apply, static_argnums=1)(
        params, cfg, *(_nhwc(io[k]) if k.startswith("x") else io[k] for k in INPUTS)))
    for name, out in (("torch CDiT", out_t), ("mwmjax CDiT", np.moveaxis(out_j, -1, 1))):
        if not np.allclose(out, io["out"], rtol=1e-4, atol=1e-5):
            err = float(np.abs(out - io["out"]).max())
            raise SystemExit(f"{name} does not reproduce NWM's cdit_io.npz (max error {err:.3g}); refusing to time it")
    return float(np.abs(out_t - io["out"]).max())


def _random_params(cfg: cdit.CDiTConfig, seed: int = 0, std: float = 0.02):
    """Random values in every leaf (a fresh init zeroes the adaLN and final layers)."""
    shapes = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: rng.normal(0, std, s.shape).astype(np.float32), shapes)


def _inputs(cfg: cdit.CDiTConfig, batch: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    s, c = cfg.input_size, cfg.in_channels
    return {
        "x": rng.normal(size=(batch, c, s, s)).astype(np.float32),
        "t": rng.integers(0, 1000, size=(batch,)).astype(np.int64),
        "y": rng.normal(size=(batch, 3)).astype(np.float32),
        "x_cond": rng.normal(size=(batch, cfg.context_size, c, s, s)).astype(np.float32),
        "rel_t": rng.uniform(-0.5, 0.5, size=(batch,)).astype(np.float32),
    }


def torch_cdit(params: dict, cfg: cdit.CDiTConfig):
    """experiments/torch_cdit.py's CDiT for cfg, in eval mode, holding our parameters (NWM's names)."""
    torch = _torch()
    from experiments.torch_cdit import CDiT

    model = CDiT(input_size=cfg.input_size, patch_size=cfg.patch_size, in_channels=cfg.in_channels,
                 hidden_size=cfg.hidden_size, depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
                 context_size=cfg.context_size, learn_sigma=cfg.learn_sigma).eval()
    model.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in from_params(params, cfg).items()})
    return model


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def pair(cfg: cdit.CDiTConfig, batch: int, rounds: int, dot, torch_dtype: str = "float32") -> dict:
    """Time ours (in cfg.dtype) and torch (float32, or under CPU autocast to bfloat16) interleaved
    on the same weights and inputs; also the jnp.dot rate."""
    torch = _torch()
    params = _random_params(cfg)
    model = torch_cdit(params, cfg)
    io = _inputs(cfg, batch)
    t_args = tuple(torch.from_numpy(io[k]) for k in INPUTS)
    j_args = tuple(jnp.asarray(_nhwc(io[k]) if k.startswith("x") else io[k]) for k in INPUTS)
    jparams = jax.device_put(params)
    f = jax.jit(cdit.apply, static_argnums=1)
    t0 = time.perf_counter()
    f.lower(jparams, cfg, *j_args).compile()
    compile_s = time.perf_counter() - t0

    def ours():
        return f(jparams, cfg, *j_args).block_until_ready()

    def theirs():
        with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=torch_dtype == "bfloat16"):
            return model(*t_args)

    out_j, out_t = np.moveaxis(np.asarray(ours()), -1, 1), theirs().float().numpy()  # warm-up, and the outputs compared
    diff = float(np.abs(out_j - out_t).max() / max(np.abs(out_t).max(), 1e-30))
    tj, tt, td = [], [], []
    for _ in range(rounds):
        tj.append(_timed(ours))
        tt.append(_timed(theirs))
        td.append(_timed(dot))
    flops = cdit.forward_flops(cfg, batch)
    dot_gflops = DOT_FLOPS / min(td) / 1e9
    return {
        "compile_s": compile_s, "rel_diff": diff,
        "ours_min": min(tj) / batch, "ours_med": statistics.median(tj) / batch,
        "torch_min": min(tt) / batch, "torch_med": statistics.median(tt) / batch,
        "gflops": flops / min(tj) / 1e9, "dot_gflops": dot_gflops,
    }


DOT_N = 2048
DOT_FLOPS = 2 * DOT_N**3


def make_dot(n: int, dtype: str = "float32"):
    """A timed (n, n) matmul in dtype (bfloat16: float32 accumulation, as the CDiT's matmuls)."""
    global DOT_FLOPS
    DOT_FLOPS = 2 * n**3
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda a: jnp.matmul(a, a, preferred_element_type=jnp.float32))
    f(a).block_until_ready()
    return lambda: f(a).block_until_ready()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=["CDiT-S/2", "CDiT-B/2"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    ap.add_argument("--full", action="store_true", help="add batch 120")
    ap.add_argument("--rounds", type=int, default=7, help="timed calls per framework, interleaved")
    ap.add_argument("--quick", action="store_true", help="tiny shapes (input 8, h 96, depth 2, batch 2), 2 rounds")
    ap.add_argument("--threads", type=int, default=0,
                    help="pin the process to this many cores and give torch as many threads (0: all, as is)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="our CDiT's compute dtype")
    ap.add_argument("--torch-dtype", choices=["float32", "bfloat16"],
                    help="torch's: float32, or bfloat16 under CPU autocast (default: --dtype)")
    ap.add_argument("--fixtures", type=Path, default=FIXTURES)
    a = ap.parse_args(argv)
    torch = _torch()
    if a.threads:  # before JAX starts its CPU client, which sizes its thread pool from the affinity mask
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: a.threads])
        torch.set_num_threads(a.threads)
    err = check_parity(a.fixtures)
    print(f"parity: torch CDiT reproduces NWM's cdit_io.npz (max abs error {err:.2g}); so does ours")
    if a.quick:
        runs = [("tiny", cdit.CDiTConfig(**FIXTURE_CFG, dtype=a.dtype), 2)]
        rounds, dot = 2, make_dot(256, a.dtype)
    else:
        batches = a.batches + ([120] if a.full and 120 not in a.batches else [])
        runs = [(m, cdit.CDiTConfig.preset(m, dtype=a.dtype), b) for m in a.models for b in batches]
        rounds, dot = a.rounds, make_dot(DOT_N, a.dtype)
    torch_dtype = a.torch_dtype or a.dtype
    print(f"jax {jax.__version__} ({jax.default_backend()}), torch {torch.__version__} "
          f"({torch.get_num_threads()} threads) on {len(os.sched_getaffinity(0))} cores; ours {runs[0][1].dtype}, torch "
          f"{torch_dtype}, ctx {runs[0][1].context_size}, "
          f"{runs[0][1].input_size}²×{runs[0][1].in_channels} latents; {rounds} interleaved rounds\n")
    print("| model | batch | torch ms/sample min · med | ours ms/sample min · med | × (min) | × (med) "
          "| ours GFLOP/s | % of jnp.dot | compile s | max rel diff |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for name, cfg, b in runs:
        r = pair(cfg, b, rounds, dot, torch_dtype)
        rows.append((name, b, r))
        print(f"| {name} | {b} | {1e3 * r['torch_min']:.1f} · {1e3 * r['torch_med']:.1f} "
              f"| {1e3 * r['ours_min']:.1f} · {1e3 * r['ours_med']:.1f} "
              f"| {r['torch_min'] / r['ours_min']:.2f} | {r['torch_med'] / r['ours_med']:.2f} "
              f"| {r['gflops']:.0f} | {100 * r['gflops'] / r['dot_gflops']:.0f} % of {r['dot_gflops']:.0f} "
              f"| {r['compile_s']:.1f} | {r['rel_diff']:.1e} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
