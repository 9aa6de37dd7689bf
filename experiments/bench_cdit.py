"""CDiT forward benchmark: compile time, samples/s and achieved GFLOP/s against the machine's own
large-matmul throughput measured in the same run.

    python experiments/bench_cdit.py [--models CDiT-S/2 CDiT-B/2] [--batches 1 8 120] [--dtype float32]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from mwmjax import cdit


def _time(fn, *args, repeats=3):
    fn(*args).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return best


def matmul_gflops(n: int = 2048, dtype=jnp.float32) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
    f = jax.jit(lambda a: a @ a)
    return 2 * n**3 / _time(f, a, repeats=5) / 1e9


def bench(name: str, batch: int, dtype: str):
    return bench_cfg(cdit.CDiTConfig.preset(name, dtype=dtype), batch)


def bench_cfg(cfg: cdit.CDiTConfig, batch: int):
    """(compile s, samples/s, achieved GFLOP/s) of one jitted forward at `batch`."""
    params = cdit.init(jax.random.PRNGKey(0), cfg)
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    s = cfg.input_size
    x = jax.random.normal(k[0], (batch, s, s, cfg.in_channels))
    xc = jax.random.normal(k[1], (batch, cfg.context_size, s, s, cfg.in_channels))
    t = jnp.full((batch,), 500)
    y = jax.random.normal(k[2], (batch, 3))
    rel = jnp.full((batch,), 1 / 128)
    f = jax.jit(cdit.apply, static_argnums=1)
    t0 = time.perf_counter()
    f.lower(params, cfg, x, t, y, xc, rel).compile()
    compile_s = time.perf_counter() - t0
    sec = _time(lambda *a: f(params, cfg, *a), x, t, y, xc, rel)
    return compile_s, batch / sec, cdit.forward_flops(cfg, batch) / sec / 1e9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", nargs="+", default=["CDiT-S/2", "CDiT-B/2"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 8, 120])
    ap.add_argument("--dtype", default="float32")
    a = ap.parse_args()
    peak = matmul_gflops(dtype=jnp.bfloat16 if a.dtype == "bfloat16" else jnp.float32)
    print(f"backend: {jax.default_backend()} ({jax.devices()[0].device_kind}), dtype {a.dtype}")
    print(f"large jnp.dot (2048³): {peak:.1f} GFLOP/s\n")
    print("| model | batch | compile s | samples/s | GFLOP/s | % of matmul |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in a.models:
        for b in a.batches:
            c, sps, gf = bench(name, b, a.dtype)
            print(f"| {name} | {b} | {c:.1f} | {sps:.1f} | {gf:.1f} | {100 * gf / peak:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
