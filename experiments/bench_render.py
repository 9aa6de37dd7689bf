"""Throughput of the built-in world's ray caster (and robot step) on this machine.

    python experiments/bench_render.py [--batch 256] [--sizes 32 64 128] [--seconds 2]

Prints a Markdown table: compile time and frames/s per image size for a batch of random
free-space poses in the default 20×20 world (90° field of view).
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.sim.render import render
from mwmjax.sim.robot import free_space_sample, step_batch
from mwmjax.sim.world import make_world


def _timed(fn, seconds: float) -> tuple[float, float]:
    """(calls per wall second, process CPU seconds per call) of fn() (already compiled), over about `seconds`.

    CPU time counts every thread, so it is the cost on a machine shared with other work."""
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return n / dt, (time.process_time() - c0) / n


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    world = make_world(args.seed)
    keys = jax.random.split(jax.random.key(args.seed), args.batch)
    poses = jax.vmap(lambda k: free_space_sample(world, k))(keys).block_until_ready()
    fov = math.radians(90.0)

    print(f"device: {jax.devices()[0]} · CPUs visible: {os.cpu_count()} · batch {args.batch} · world 20x20 · fov 90°\n")
    print("| image | compile (s) | batch wall (ms) | frames/s (wall) | CPU ms per batch | frames per CPU-second |")
    print("|---|---:|---:|---:|---:|---:|")
    for s in args.sizes:
        t0 = time.perf_counter()
        render(world, poses, s, s, fov).block_until_ready()
        compile_s = time.perf_counter() - t0
        rate, cpu = _timed(lambda s=s: render(world, poses, s, s, fov).block_until_ready(), args.seconds)
        print(
            f"| {s}×{s} | {compile_s:.2f} | {1000.0 / rate:.1f} | {rate * args.batch:,.0f} | {1000 * cpu:.1f} "
            f"| {args.batch / cpu:,.0f} |"
        )

    actions = jnp.asarray(np.random.default_rng(0).normal(0, 0.3, (args.batch, 3)), jnp.float32)
    t0 = time.perf_counter()
    step_batch(world, poses, actions)[0].block_until_ready()
    compile_s = time.perf_counter() - t0
    rate, _ = _timed(lambda: step_batch(world, poses, actions)[0].block_until_ready(), args.seconds)
    print(f"\n| robot step (batch {args.batch}, ~0.3 m moves) | compile (s) | steps/s |")
    print("|---|---:|---:|")
    print(f"| step_batch | {compile_s:.2f} | {rate * args.batch:,.0f} |")


if __name__ == "__main__":
    main()
