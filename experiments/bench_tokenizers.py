"""Throughput of the SD-VAE (encode, decode) and LPIPS (forward, and forward+grad as in ACC
post-training) on the current JAX backend; prints a Markdown table.

    python experiments/bench_tokenizers.py                        # 224x224, batch 8 and 120
    python experiments/bench_tokenizers.py --vae ~/models/sd-vae-ft-ema --batches 8 --parts vae
    python experiments/bench_tokenizers.py --batches 8 --lpips-nets alex --vae-batches 1,8
    python experiments/bench_tokenizers.py --parts vae --vae-batches 2 --dtypes float32,bfloat16

Without --vae the VAE has the sd-vae-ft-ema architecture with random weights (throughput does
not depend on the values); LPIPS uses the cached pretrained weights when present, else random.
bfloat16 gives the VAE bf16 operands with float32 accumulation (`TokenizerConfig.dtype`) and LPIPS
bf16 inputs; the last column is the largest difference from the float32 output, relative to its
largest value.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import lpips as L
from mwmjax import vae, weights
from mwmjax.checkpoints import diffusers


def random_like(tree_shapes, seed=0):
    """Random float32 arrays of the given shapes, scaled 1/√fan-in (fast: no per-shape compile)."""
    rng = np.random.default_rng(seed)

    def one(s):
        fan_in = int(np.prod(s.shape[:-1])) if len(s.shape) > 1 else 1
        return jnp.asarray(rng.standard_normal(s.shape, np.float32) / np.sqrt(fan_in))

    return jax.tree_util.tree_map(one, tree_shapes)


def timed(fn, *args, repeats: int) -> tuple[float, float, np.ndarray]:
    """(compile+first call seconds, median seconds of `repeats` further calls, the output)."""
    t0 = time.perf_counter()
    out = np.asarray(jax.block_until_ready(fn(*args)), np.float32)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--batches", default="8,120", help="LPIPS batch sizes")
    ap.add_argument("--vae-batches", default=None, help="VAE batch sizes (default: --batches)")
    ap.add_argument("--parts", default="vae,lpips")
    ap.add_argument("--lpips-nets", default="alex,vgg")
    ap.add_argument("--vae", default=None, help="a diffusers AutoencoderKL folder (default: random SD-VAE)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtypes", default="float32", help="comma-separated: float32, bfloat16")
    args = ap.parse_args(argv)

    parts = args.parts.split(",")
    batches = [int(b) for b in args.batches.split(",")]
    vae_batches = [int(b) for b in (args.vae_batches or args.batches).split(",")]
    dtypes = args.dtypes.split(",")
    bad = [d for d in dtypes if d not in ("float32", "bfloat16")]
    if bad:
        raise SystemExit(f"--dtypes: {bad[0]!r} is not float32 or bfloat16")
    size = args.size
    dev = jax.devices()[0]
    backend = f"{jax.default_backend()} ({dev.device_kind})"
    rows = []

    if "vae" in parts:
        if args.vae:
            vparams, vcfg = diffusers.load_vae(args.vae)
            src = args.vae
        else:
            vcfg = vae.VAEConfig()
            vparams = random_like(jax.eval_shape(lambda: vae.init_vae(jax.random.PRNGKey(0), vcfg)))
            src = "random sd-vae-ft-ema architecture"
        f = vcfg.downsample_factor
        for b in vae_batches:
            x = jax.random.uniform(jax.random.PRNGKey(b), (b, size, size, 3), jnp.float32, -1, 1)
            z = jax.random.normal(jax.random.PRNGKey(b), (b, size // f, size // f, vcfg.latent_channels))
            for dt in dtypes:
                enc = jax.jit(lambda p, x, dt=dt: vae.encode(p, vcfg, x, jnp.dtype(dt))[0])
                dec = jax.jit(lambda p, z, dt=dt: vae.decode(p, vcfg, z, jnp.dtype(dt)))
                for name, fn, arg in (("VAE encode", enc, x), ("VAE decode", dec, z)):
                    rows.append((name, src, dt, b, *timed(fn, vparams, arg, repeats=args.repeats)))

    if "lpips" in parts:
        for net in args.lpips_nets.split(","):
            cfg = L.LPIPSConfig(net)
            if weights.lpips_weights_path(net).exists():
                params, _ = L.load_lpips(net)
                src = "pretrained"
            else:
                params = random_like(jax.eval_shape(lambda cfg=cfg: L.init_lpips(jax.random.PRNGKey(0), cfg)))
                src = "random"
            for b in batches:
                k1, k2 = jax.random.split(jax.random.PRNGKey(b))
                a = jax.random.uniform(k1, (b, size, size, 3), jnp.float32, -1, 1)
                c = jax.random.uniform(k2, (b, size, size, 3), jnp.float32, -1, 1)
                for dt in dtypes:
                    fwd = jax.jit(lambda p, a, b, cfg=cfg, dt=dt: L.lpips(p, cfg, a.astype(dt), b.astype(dt)))
                    grad = jax.jit(jax.grad(lambda a, p, b, cfg=cfg, dt=dt: jnp.sum(L.lpips(p, cfg, a.astype(dt), b.astype(dt)))))
                    rows.append((f"LPIPS-{net}", src, dt, b, *timed(fwd, params, a, c, repeats=args.repeats)))
                    rows.append((f"LPIPS-{net} + grad", src, dt, b,
                                 *timed(lambda p, a, c, grad=grad: grad(a, p, c), params, a, c, repeats=args.repeats)))

    print(f"Backend: {backend}; images {size}x{size}; median of {args.repeats} calls after a warm-up call; "
          "items are images (VAE) or image pairs (LPIPS).\n")
    print("| computation | weights | dtype | batch | ms / call | items / s | first call (compile) s | vs float32 |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    ref = {(name, b): out for name, _, dt, b, _, _, out in rows if dt == "float32"}
    for name, src, dt, b, first, t, out in rows:
        r = ref.get((name, b))
        diff = f"{float(np.abs(out - r).max() / np.abs(r).max()):.1e}" if r is not None and dt != "float32" else ""
        print(f"| {name} | {src} | {dt} | {b} | {1e3 * t:.1f} | {b / t:.1f} | {first:.1f} | {diff} |")


if __name__ == "__main__":
    main()
