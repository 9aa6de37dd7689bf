"""Sweep benchmark: K demo-size training runs advanced by one vmapped step (`mwm sweep`) against
the same K runs stepped one after another with the solo step (`mwm train`), in the same process.

Both ways run the same step function (`stage1.train_step`, or `acc.acc_step` with --acc) with
each run's own state, batch, key and learning rate. A third row is the bound no stacking can beat
on a device that is already busy: one run whose batch is the K runs' batches together (each of
its steps counts K). The ways are measured in alternating rounds,
so a machine whose load changes during the run slows both alike; the table gives the median
rate of each way (run-steps per second: K steps of the stacked program count K) and the ratio.
Compile seconds are per program: K separate `mwm train` processes would each pay the solo one.

    python experiments/bench_sweep.py [--runs 8] [--steps 3] [--rounds 3] [--acc] [--model demo|tiny]
    python experiments/bench_sweep.py --end-to-end [--runs 8] [--steps 50]

`--end-to-end` times what a user waits for: `mwm sweep stage1` on tiny_stage1.yaml (K learning
rates, data, compilation, checkpoints and outputs included) against the same K runs made by
`mwm train stage1` one after another (each compiles its own step, as separate processes do).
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

# name -> (CDiT, space-to-depth, Stage I batch, goals, ACC batch); 32×32 frames.
# demo: mwmjax/configs/demo_stage1.yaml / demo_acc.yaml; tiny: tiny_stage1.yaml's width, depth, context and batch
MODELS = {
    "demo": (cdit.CDiTConfig(input_size=16, in_channels=12, hidden_size=64, depth=4, num_heads=4, context_size=4),
             2, 8, 4, 4),
    "tiny": (cdit.CDiTConfig(input_size=16, in_channels=12, hidden_size=64, depth=2, num_heads=4, context_size=2),
             2, 4, 2, 2),
}
IMG = 32


def _batch(key, ctx: int, b: int, future: int, acc_batch: bool) -> dict:
    k = jax.random.split(key, 4)
    out = {"obs": jax.random.uniform(k[0], (b, ctx, IMG, IMG, 3), minval=-1, maxval=1),
           "actions": jax.random.normal(k[2], (b, future, 3)), "rel_t": jnp.full((b, future), 1 / 128)}
    out["targets" if acc_batch else "goals"] = jax.random.uniform(k[1], (b, future, IMG, IMG, 3), minval=-1, maxval=1)
    return out


def _problem(model: str, runs: int, use_acc: bool):
    """-> (update, setup, shared, K states, K batches, K hypers, the solo step's maker): one run per
    seed and lr."""
    mcfg, s2d, b, g, acc_b = MODELS[model]
    tok = pixel_tokenizer(space_to_depth=s2d)
    ctx = mcfg.context_size
    params = cdit.init(jax.random.PRNGKey(0), mcfg)
    lrs = np.geomspace(1e-4, 1e-3, runs)
    keys = [jax.random.PRNGKey(s) for s in range(runs)]
    if use_acc:
        lc = LPIPSConfig("alex")
        cfg = acc.ACCConfig(batch_size=acc_b, lora=lora.LoRAConfig(r=16, alpha=4, dropout=0.1))  # the demo's ACC
        setup = acc.ACCSetup(mcfg, tok, cfg, lc)
        shared = acc.Frozen(params, None, init_lpips(jax.random.PRNGKey(1), lc))
        states = [acc.init_state(k, params, cfg) for k in keys]
        batches = [_batch(k, ctx, acc_b, 8, True) for k in keys]
        hypers = [dataclasses.replace(cfg, lr=float(lr)).hypers() for lr in lrs]
        return acc.acc_step, setup, shared, states, batches, hypers, acc.make_acc_step
    cfg = stage1.Stage1Config(batch_size=b, lr=3e-4, clip_norm=10.0, ema_decay=0.995)  # the demo's Stage I
    setup = stage1.Stage1Setup(mcfg, tok, cfg)
    states = [stage1.init_state(cdit.init(k, mcfg)) for k in keys]
    batches = [_batch(k, ctx, b, g, False) for k in keys]
    hypers = [dataclasses.replace(cfg, lr=float(lr)).hypers() for lr in lrs]
    return stage1.train_step, setup, None, states, batches, hypers, stage1.make_train_step


def end_to_end(runs: int, steps: int) -> None:
    import tempfile
    from pathlib import Path

    from mwmjax.config import override
    from mwmjax.train import loop
    from mwmjax.train.config import load_config

    cfg = override(load_config(Path(__file__).parent / "configs" / "tiny_stage1.yaml"), "log.every=1000000",
                   "log.ckpt_every=1000000")
    grid = {"train.lr": [float(x) for x in np.geomspace(1e-4, 1e-3, runs)]}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = sweep.run_sweep("stage1", cfg, grid, 1, Path(tmp) / "sweep", max_steps=steps, progress=False)
        t_sweep = time.perf_counter() - t0
        t0 = time.perf_counter()
        for r in sweep.plan(cfg, grid, 1):
            loop.train("stage1", r.cfg, Path(tmp) / r.name, max_steps=steps, progress=False)
        t_seq = time.perf_counter() - t0
    print(f"backend: {jax.default_backend()}; tiny_stage1.yaml, {runs} runs × {steps} steps, wall clock in all\n")
    print("| way | compilations | seconds | run-steps/s |")
    print("|---|---:|---:|---:|")
    print(f"| mwm sweep | {summary['compiles']} | {t_sweep:.1f} | {runs * steps / t_sweep:.2f} |")
    print(f"| mwm train × {runs} | {runs} | {t_seq:.1f} | {runs * steps / t_seq:.2f} |")
    print(f"\nsweep / one by one: {t_seq / t_sweep:.2f}× faster")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=None, help="steps per run in each timed round (3; end to end: 50)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of both ways")
    ap.add_argument("--acc", action="store_true", help="the demo's ACC + ICSD step instead of Stage I")
    ap.add_argument("--model", choices=sorted(MODELS), default="demo", help="demo size, or tiny_stage1.yaml's")
    ap.add_argument("--end-to-end", action="store_true", help="mwm sweep against mwm train runs, wall clock")
    a = ap.parse_args()
    if a.end_to_end:
        return end_to_end(a.runs, a.steps or 50)
    k, n = a.runs, a.steps or 3
    update, setup, shared, states, batches, hypers, make_solo = _problem(a.model, k, a.acc)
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
    big_batch = {name: jnp.concatenate([bt[name] for bt in batches]) for name in batches[0]}
    big = make_solo(setup)
    t0 = time.perf_counter()
    big_state, m = big(jax.tree_util.tree_map(jnp.copy, states[1]), big_batch, step_keys[0], shared, hypers[0])
    jax.block_until_ready(m)
    compile_big = time.perf_counter() - t0

    rates = {"vmapped": [], "one after another": [], f"one run, {k}× batch": []}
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
        t0 = time.perf_counter()
        for _ in range(n):
            big_state, m = big(big_state, big_batch, step_keys[0], shared, hypers[0])
        jax.block_until_ready(m)
        rates[f"one run, {k}× batch"].append(k * n / (time.perf_counter() - t0))

    mcfg, _, b, g, acc_b = MODELS[a.model]
    what = f"ACC + ICSD (8 frames, DDIM 5, LPIPS, batch {acc_b})" if a.acc else f"Stage I ({b} obs × {g} goals)"
    print(f"backend: {jax.default_backend()} ({jax.devices()[0].device_kind}); {k} runs of the {a.model} CDiT "
          f"(h {mcfg.hidden_size}, depth {mcfg.depth}), {what}; "
          f"{a.rounds} alternating rounds of {n} steps per run\n")
    print("| way | compile s | run-steps/s (median) | per round |")
    print("|---|---:|---:|---|")
    for way, c in zip(rates, (compile_stacked, compile_solo, compile_big)):
        r = rates[way]
        print(f"| {way} | {c:.1f} | {np.median(r):.2f} | {', '.join(f'{x:.2f}' for x in r)} |")
    ratio = np.median(rates["vmapped"]) / np.median(rates["one after another"])
    print(f"\nvmapped / one after another: {ratio:.2f}×  (K solo processes would also compile {k}× {compile_solo:.1f} s)")


if __name__ == "__main__":
    main()
