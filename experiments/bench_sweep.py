"""Sweep benchmark: K demo-size training runs advanced by one vmapped step (`mwm sweep`) against
the same K runs stepped one after another with the solo step (`mwm train`), in the same process.

Both ways run the same step function (`stage1.train_step`, or `acc.acc_step` with --acc) with
each run's own state, batch, key and learning rate. The two are measured in alternating rounds,
so a machine whose load changes during the run slows both alike; the table gives the median
rate of each way (run-steps per second: K steps of the stacked program count K) and the ratio.
Compile seconds are per program: K separate `mwm train` processes would each pay the solo one.

    python experiments/bench_sweep.py [--runs 8] [--steps 3] [--rounds 3] [--acc]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit, lora
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.tokenizer import pixel_tokenizer
from mwmjax.train import acc, stage1, sweep

# the demo's CDiT (mwmjax/configs/demo_stage1.yaml): 32×32 frames, 2× space-to-depth, h 64, depth 4
DEMO = cdit.CDiTConfig(input_size=16, in_channels=12, hidden_size=64, depth=4, num_heads=4, context_size=4)
IMG = 32


def _batch(key, b: int, future: int, acc_batch: bool) -> dict:
    k = jax.random.split(key, 4)
    ctx = DEMO.context_size
    out = {"obs": jax.random.uniform(k[0], (b, ctx, IMG, IMG, 3), minval=-1, maxval=1),
           "actions": jax.random.normal(k[2], (b, future, 3)), "rel_t": jnp.full((b, future), 1 / 128)}
    out["targets" if acc_batch else "goals"] = jax.random.uniform(k[1], (b, future, IMG, IMG, 3), minval=-1, maxval=1)
    return out


def _problem(runs: int, use_acc: bool):
    """-> (update, setup, shared, K states, K batches, K hypers): one run per seed and lr."""
    tok = pixel_tokenizer(space_to_depth=2)
    params = cdit.init(jax.random.PRNGKey(0), DEMO)
    lrs = np.geomspace(1e-4, 1e-3, runs)
    keys = [jax.random.PRNGKey(s) for s in range(runs)]
    if use_acc:
        lc = LPIPSConfig("alex")
        cfg = acc.ACCConfig(batch_size=4, lora=lora.LoRAConfig(r=16, alpha=4, dropout=0.1))  # the demo's ACC
        setup = acc.ACCSetup(DEMO, tok, cfg, lc)
        shared = acc.Frozen(params, None, init_lpips(jax.random.PRNGKey(1), lc))
        states = [acc.init_state(k, params, cfg) for k in keys]
        batches = [_batch(k, 4, 8, True) for k in keys]
        hypers = [acc.ACCHypers.of(dataclasses.replace(cfg, lr=float(lr))) for lr in lrs]
        return acc.acc_step, setup, shared, states, batches, hypers, acc.make_acc_step
    cfg = stage1.Stage1Config(batch_size=8, lr=3e-4, clip_norm=10.0, ema_decay=0.995)  # the demo's Stage I
    setup = stage1.Stage1Setup(DEMO, tok, cfg)
    states = [stage1.init_state(cdit.init(k, DEMO)) for k in keys]
    batches = [_batch(k, 8, 4, False) for k in keys]
    hypers = [stage1.Stage1Hypers.of(dataclasses.replace(cfg, lr=float(lr))) for lr in lrs]
    return stage1.train_step, setup, None, states, batches, hypers, stage1.make_train_step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=3, help="steps per run in each timed round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of both ways")
    ap.add_argument("--acc", action="store_true", help="the demo's ACC + ICSD step instead of Stage I")
    a = ap.parse_args()
    k, n = a.runs, a.steps
    update, setup, shared, states, batches, hypers, make_solo = _problem(k, a.acc)
    step_keys = [jax.random.PRNGKey(100 + i) for i in range(k)]

    solo = make_solo(setup)
    stacked = sweep.stacked_step(update, setup)
    s_state, s_batch = jax.device_put(sweep.stack(states)), jax.device_put(sweep.stack(batches))
    s_keys, s_hypers = jnp.stack(step_keys), sweep.stack(hypers)

    t0 = time.perf_counter()
    s_state, m = stacked(s_state, s_batch, s_keys, s_hypers, shared)
    jax.block_until_ready(m)
    compile_stacked = time.perf_counter() - t0
    t0 = time.perf_counter()
    states[0], m = solo(states[0], batches[0], step_keys[0], shared, hypers[0])
    jax.block_until_ready(m)
    compile_solo = time.perf_counter() - t0

    rates = {"vmapped": [], "one after another": []}
    for _ in range(a.rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            s_state, m = stacked(s_state, s_batch, s_keys, s_hypers, shared)
        jax.block_until_ready(m)
        rates["vmapped"].append(k * n / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for i in range(k):
            for _ in range(n):
                states[i], m = solo(states[i], batches[i], step_keys[i], shared, hypers[i])
            jax.block_until_ready(m)
        rates["one after another"].append(k * n / (time.perf_counter() - t0))

    what = "ACC + ICSD (8 frames, DDIM 5, LPIPS, batch 4)" if a.acc else "Stage I (8 obs × 4 goals)"
    print(f"backend: {jax.default_backend()} ({jax.devices()[0].device_kind}); {k} runs of the demo CDiT, {what}; "
          f"{a.rounds} alternating rounds of {n} steps per run\n")
    print("| way | compile s | run-steps/s (median) | per round |")
    print("|---|---:|---:|---|")
    for way, c in (("vmapped", compile_stacked), ("one after another", compile_solo)):
        r = rates[way]
        print(f"| {way} | {c:.1f} | {np.median(r):.2f} | {', '.join(f'{x:.2f}' for x in r)} |")
    ratio = np.median(rates["vmapped"]) / np.median(rates["one after another"])
    print(f"\nvmapped / one after another: {ratio:.2f}×  (K solo processes would also compile {k}× {compile_solo:.1f} s)")


if __name__ == "__main__":
    main()
