"""Training-step benchmark: compile time, steps/s and peak memory of the Stage I step, the ACC
(+ ICSD) step and the tokenizer's (VAE) step, for small CPU configs and (with --xl, meant for an
accelerator) CDiT-XL/2 shapes.

    python experiments/bench_train.py [--xl] [--steps 5]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import jax.numpy as jnp

from mwmjax import cdit, lora, vae
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.tokenizer import pixel_tokenizer
from mwmjax.train import acc, stage1
from mwmjax.train import vae as train_vae


def _peak_mb() -> float:
    dev = jax.devices()[0]
    stats = getattr(dev, "memory_stats", lambda: None)()
    if stats and "peak_bytes_in_use" in stats:
        return stats["peak_bytes_in_use"] / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # host RSS (MiB) on CPU


def _time(f, args, steps):
    t0 = time.perf_counter()
    out = f(*args)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    state = out[0]
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = f(state, *args[1:])
    jax.block_until_ready(m)
    return compile_s, steps / (time.perf_counter() - t0)


def bench(name, cfg: cdit.CDiTConfig, b: int, g: int, acc_b: int, n_future: int, img: int, steps: int):
    tok = pixel_tokenizer(space_to_depth=img // cfg.input_size)
    k = jax.random.split(jax.random.PRNGKey(0), 6)
    params = cdit.init(k[0], cfg)
    ctx = cfg.context_size
    batch = {"obs": jax.random.uniform(k[1], (b, ctx, img, img, 3), minval=-1, maxval=1),
             "goals": jax.random.uniform(k[2], (b, g, img, img, 3), minval=-1, maxval=1),
             "actions": jax.random.normal(k[3], (b, g, 3)), "rel_t": jnp.full((b, g), 1 / 128)}
    f1 = stage1.make_train_step(stage1.Stage1Setup(cfg, tok, stage1.Stage1Config()), donate=False)
    c1, s1 = _time(lambda st, bt, key: f1(st, bt, key, None), (stage1.init_state(params), batch, k[4]), steps)
    rows = [(name, "Stage I", f"{b}×{g}", c1, s1, _peak_mb())]
    lc = LPIPSConfig("alex")
    acfg = acc.ACCConfig(lora=lora.LoRAConfig(r=64, alpha=16, dropout=0.1))
    abatch = {"obs": batch["obs"][:acc_b],
              "targets": jax.random.uniform(k[5], (acc_b, n_future, img, img, 3), minval=-1, maxval=1),
              "actions": jax.random.normal(k[3], (acc_b, n_future, 3)), "rel_t": jnp.full((acc_b, n_future), 1 / 128)}
    frozen = acc.Frozen(params, None, init_lpips(k[0], lc))
    f2 = acc.make_acc_step(acc.ACCSetup(cfg, tok, acfg, lc), donate=False)
    c2, s2 = _time(lambda st, bt, key: f2(st, bt, key, frozen), (acc.init_state(k[1], params, acfg), abatch, k[4]), steps)
    rows.append((name, f"ACC+ICSD ({n_future} frames, DDIM {acfg.train_steps})", f"{acc_b}", c2, s2, _peak_mb()))
    return rows


def bench_vae(name, arch: vae.VAEConfig, b: int, img: int, lpips_weight: float, steps: int):
    """The VAE step (L1 + LPIPS + KL, AdamW, the non-finite guard) on (b, img, img, 3) images."""
    lc = LPIPSConfig("alex")
    tc = train_vae.VAETrainConfig(lr=1e-4, warmup=0, steps=10, lpips_weight=lpips_weight)
    f = train_vae.make_train_step(arch, tc, lc, donate=False)
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.uniform(k[1], (b, img, img, 3), minval=-1, maxval=1)
    lp = init_lpips(k[2], lc)
    c, s = _time(lambda st, xb, key: f(st, xb, key, lp), (train_vae.init_state(vae.init_vae(k[0], arch)), x, k[2]), steps)
    return [(name, f"VAE (LPIPS weight {lpips_weight:g})", f"{b}", c, s, _peak_mb())]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--xl", action="store_true", help="also CDiT-XL/2 at 224×224 (28×28×4 latents); needs an accelerator")
    ap.add_argument("--steps", type=int, default=3)
    a = ap.parse_args()
    print(f"backend: {jax.default_backend()} ({jax.devices()[0].device_kind})\n")
    print("| model | step | batch | compile s | steps/s | peak MiB |")
    print("|---|---|---:|---:|---:|---:|")
    small = cdit.CDiTConfig(input_size=16, in_channels=12, hidden_size=64, depth=4, num_heads=4, context_size=4)
    todo = [("demo CDiT (h64 d4, 32×32 px)", small, 8, 4, 4, 8, 32)]
    if a.xl:
        # XL transformer shapes (28×28 latent grid, 4 context frames) on a pixel tokenizer of 56×56 frames
        todo.append(("CDiT-XL/2 (28×28×12, bf16)", cdit.CDiTConfig.preset("CDiT-XL/2", in_channels=12, dtype="bfloat16"),
                     12, 4, 2, 8, 56))
    vaes = [("tiny VAE (8, 8), 16×16", vae.VAEConfig(block_out_channels=(8, 8), layers_per_block=1, norm_num_groups=4),
             2, 16, 0.0),
            ("world64 tokenizer (16, 32, 64, 64), 64×64",  # the shipped one's architecture (world64_vae.yaml)
             vae.VAEConfig(block_out_channels=(16, 32, 64, 64), layers_per_block=1, norm_num_groups=8), 8, 64, 1.0)]
    runs = [(bench, args) for args in todo] + [(bench_vae, args) for args in vaes]
    for fn, args in runs:  # each printed as soon as it is measured
        for r in fn(*args, steps=a.steps):
            print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.1f} | {r[4]:.3f} | {r[5]:.0f} |", flush=True)


if __name__ == "__main__":
    main()
