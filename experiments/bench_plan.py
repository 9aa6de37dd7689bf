"""CEM planning benchmarks (Markdown tables).

    python experiments/bench_plan.py                  # Table III setting on a small random CDiT,
                                                      # DDIM 5 and DDIM 25, compile time separately
    python experiments/bench_plan.py --breakdown      # where a plan's time goes (default: the demo
                                                      # model, 16 samples x 8 steps, DDIM 5, -LPIPS)
    python experiments/bench_plan.py --breakdown --model M.safetensors --num-samples 120 --repeats 3
    python experiments/bench_plan.py --nwm            # NWM's setting: CDiT-S/2 + SD-VAE at 224, DDIM 5,
                                                      # seconds per candidate-step (NWM's loop beside
                                                      # it: experiments/bench_nwm_plan.py)
    python experiments/bench_plan.py --xl --chunk 120 # CDiT-XL/2 + SD-VAE shapes (an accelerator)

The breakdown times, interleaved round by round in one process (so a shared machine slows them
alike): the whole plan; the CDiT calls it makes, alone (a scan of the same number of forwards at
the same batch sizes); the same plan graph with the CDiT replaced by a free function (everything
else: sampling, DDIM arithmetic, the context window, decoding, scoring, the CEM update); decoding
and scoring alone; the host side of a call (argument checks, keys, dispatch); and the retraces
during the timed calls. Weights are random except for --breakdown's model file.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit
from mwmjax import lpips as L
from mwmjax.compilation import TraceCounter
from mwmjax.diffusion import SamplerConfig
from mwmjax.model import WorldModel, load_model
from mwmjax.planning.cem import CEMConfig, Planner, cem_plan, plan_inputs
from mwmjax.planning.rollout import decode_frames, episode_keys, model_image_hw
from mwmjax.planning.scorers import LPIPSScorer, default_scorer
from mwmjax.tokenizer import TokenizerConfig, pixel_tokenizer

DEMO_MODEL = "mwmjax/assets/demo/stage1.safetensors"


def _random_tree(shapes, seed: int, std: float = 0.02):
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0, std, s.shape), jnp.float32), shapes)


def small_model() -> WorldModel:
    """CDiT (input 8, hidden 64, depth 2) over 32×32 pixel images (2×2 pool, 2× space-to-depth)."""
    cfg = cdit.CDiTConfig(input_size=8, patch_size=2, in_channels=12, hidden_size=64, depth=2, num_heads=4, context_size=4)
    params = _random_tree(jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg)), 0, 0.05)
    return WorldModel(params, cfg, {}, pixel_tokenizer(space_to_depth=2, pool=2), "scand")


def vae_model(preset: str, dtype: str = "float32") -> WorldModel:
    """A CDiT preset on 28×28×4 latents with the SD-VAE (224×224 images), random weights; both
    compute in `dtype` (`CDiTConfig.dtype`, `TokenizerConfig.dtype`)."""
    from mwmjax import vae

    cfg = cdit.CDiTConfig.preset(preset, dtype=dtype)
    params = _random_tree(jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg)), 0)
    vcfg = vae.VAEConfig()
    vparams = _random_tree(jax.eval_shape(lambda: vae.init_vae(jax.random.PRNGKey(0), vcfg)), 1)
    return WorldModel(params, cfg, vparams, TokenizerConfig(kind="vae", vae=vcfg, dtype=dtype), "scand")


def random_lpips():
    shapes = jax.eval_shape(lambda: L.init_lpips(jax.random.PRNGKey(0), L.LPIPSConfig()))
    return _random_tree(shapes, 2, 0.05)


def lpips_scorer(random: bool) -> LPIPSScorer:
    if random:
        return LPIPSScorer(random_lpips())
    try:
        return default_scorer()
    except Exception:  # no cached weights: the same network with random weights times the same
        return LPIPSScorer(random_lpips())


def inputs(wm: WorldModel, episodes: int):
    h, w = model_image_hw(wm)
    rng = np.random.default_rng(0)
    c = wm.cfg
    ctx = jnp.asarray(rng.normal(size=(episodes, c.context_size, c.input_size, c.input_size, c.in_channels)), jnp.float32)
    return ctx, jnp.asarray(rng.uniform(-1, 1, (episodes, h, w, 3)), jnp.float32)


def _ready(x):
    return jax.block_until_ready(x)


def interleaved(fns: dict, rounds: int) -> dict:
    """{name: fn(i)} -> {name: [seconds per round]}, each fn run once per round in turn (after one
    untimed warm-up call each)."""
    for f in fns.values():
        _ready(f(0))
    out = {k: [] for k in fns}
    for i in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            _ready(f(i + 1))
            out[k].append(time.perf_counter() - t0)
    return out


# ============================================================================ Table III setting
def bench(wm: WorldModel, sampler: str, chunk: int, repeats_timing: int, episodes: int) -> dict:
    cfg = CEMConfig(num_samples=120, topk=5, iterations=1, repeats=3, aggregate="best", len_traj=8,
                    sampler=SamplerConfig.parse(sampler), chunk=chunk)
    ctx, goal = inputs(wm, episodes)
    planner = Planner(wm, cfg, LPIPSScorer(random_lpips()), ctx, goal)
    t = interleaved({"plan": lambda i: planner(wm, ctx, goal, jax.random.PRNGKey(i)).deltas}, repeats_timing)["plan"]
    forwards = cfg.candidates * cfg.len_traj * cfg.sampler.steps + cfg.len_traj * cfg.sampler.steps  # + final rollout
    return {"compile_s": planner.compile_s, "s_per_plan": float(np.median(t)), "forwards": forwards * episodes}


# ============================================================================ breakdown
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FreeDenoiser(WorldModel):
    """The world model with its CDiT replaced by an almost free function of the same shapes: a
    plan with it costs everything but the CDiT."""

    def denoiser(self, x_cond, y, rel_t):
        return lambda x, t: jnp.concatenate([0.5 * x + 0.1 * x_cond[:, -1], jnp.zeros_like(x)], axis=-1)


def cdit_calls(wm: WorldModel, batch: int, calls: int):
    """fn(i) running `calls` sequential CDiT forwards at `batch` rows (a scan, as in the rollout)."""
    c = wm.cfg
    x = jnp.zeros((batch, c.input_size, c.input_size, c.in_channels), jnp.float32)
    xc = jnp.zeros((batch, c.context_size) + x.shape[1:], jnp.float32)
    y, r = jnp.zeros((batch, 3), jnp.float32), jnp.full((batch,), 1 / 128, jnp.float32)

    @jax.jit
    def run(params, x):
        def body(x, t):
            out = cdit.apply(params, c, x, jnp.full((batch,), t), y, xc, r)
            return x + 1e-3 * out[..., : x.shape[-1]], None

        return jax.lax.scan(body, x, jnp.arange(calls) % 1000)[0]

    return lambda i: run(wm.params, x + i)


def breakdown(wm: WorldModel, cfg: CEMConfig, scorer, episodes: int, rounds: int) -> list[tuple[str, float, str]]:
    ctx, goal = inputs(wm, episodes)
    e = episodes
    planner = Planner(wm, cfg, scorer, ctx, goal)
    free_wm = FreeDenoiser(wm.params, wm.cfg, wm.tok_params, wm.tok_cfg, wm.spec)
    free = Planner(free_wm, cfg, scorer, ctx, goal)
    rows = e * cfg.candidates
    k = cfg.sampler.steps * cfg.len_traj * cfg.iterations
    kf = cfg.sampler.steps * cfg.len_traj if cfg.final_rollout else 0
    h, w = model_image_hw(wm)
    frames = jnp.zeros((rows, wm.cfg.input_size, wm.cfg.input_size, wm.cfg.in_channels), jnp.float32)

    @jax.jit
    def score(s, z, g):  # goals prepared once per episode, as in the plan
        per_row = jax.tree_util.tree_map(lambda a: jnp.repeat(a, rows // e, axis=0), s.prepare(g))
        return s(z, decode_frames(wm, z), None, None, per_row)

    def host(i):  # what a Planner call does besides running its executable
        args = plan_inputs(wm, planner.cfg, ctx, goal, "image")
        return args[0], episode_keys(jax.random.PRNGKey(i), e)

    fns = {"plan": lambda i: planner(wm, ctx, goal, jax.random.PRNGKey(i)).deltas,
           "cdit": cdit_calls(wm, rows, k),
           "free": lambda i: free(free_wm, ctx, goal, jax.random.PRNGKey(i)).deltas,
           "score": lambda i: score(planner.scorer, frames + i, goal),
           "host": host}
    if kf:
        fns["cdit_final"] = cdit_calls(wm, e, kf)
    if isinstance(scorer, LPIPSScorer) and scorer.params is default_scorer().params:
        fns["cem_plan"] = lambda i: cem_plan(wm, ctx, goal, jax.random.PRNGKey(i), cfg).deltas  # scorer=None
    with TraceCounter() as traces:
        t = {n: float(np.median(v)) for n, v in interleaved(fns, rounds).items()}
    retraces = sum(traces[n] for n in ("cem_core", "rollout_jit", "rank_core"))
    model = t["cdit"] + t.get("cdit_final", 0.0)
    out = [("whole plan (Planner call)", t["plan"], f"compile {planner.compile_s:.1f} s, not included"),
           (f"CDiT alone: {k} calls × {rows} rows (candidates)", t["cdit"], "scan of the same forwards")]
    if kf:
        out.append((f"CDiT alone: {kf} calls × {e} rows (final rollout)", t["cdit_final"], "the plan rolled out once more"))
    out += [("plan graph with a free denoiser", t["free"], "sampling, DDIM maths, context window, decode, score, CEM"),
            (f"decode + score alone ({rows} frames)", t["score"], "inside the plan graph once per iteration"),
            ("host side of a call", t["host"], "argument checks, initial μ/σ, episode keys (no execution)"),
            *([("cem_plan(…, scorer=None) call", t["cem_plan"], "the cached default −LPIPS, the same executable")]
              if "cem_plan" in t else []),
            ("retraces during the timed calls", float(retraces), "compilations (must be 0)"),
            ("plan ÷ CDiT alone", t["plan"] / model, "target ≤ 1.5")]
    return out


# ============================================================================ NWM's setting
def nwm_setting(samples: int, len_traj: int, rounds: int, chunk: int, dtype: str = "float32") -> dict:
    """CEM with CDiT-S/2 + SD-VAE at 224, DDIM 5, one repeat, one iteration, no final rollout
    (NWM's planner loop scores candidates only): seconds per candidate-step, with the plan's CDiT
    forwards alone and its decode + −LPIPS alone timed in the same rounds."""
    wm = vae_model("CDiT-S/2", dtype)
    cfg = CEMConfig(num_samples=samples, topk=2, iterations=1, repeats=1, len_traj=len_traj, sampler=SamplerConfig("ddim", 5),
                    chunk=chunk, final_rollout=False)
    ctx, goal = inputs(wm, 1)
    scorer = LPIPSScorer(random_lpips())
    planner = Planner(wm, cfg, scorer, ctx, goal)
    z = jnp.zeros((samples,) + ctx.shape[2:], jnp.float32)
    score = jax.jit(lambda s, m, z, g: s(z, decode_frames(m, z), None, None, s.prepare(g)))
    t = interleaved({"plan": lambda i: planner(wm, ctx, goal, jax.random.PRNGKey(i)).deltas,
                     "cdit": cdit_calls(wm, samples, cfg.sampler.steps * len_traj),
                     "score": lambda i: score(scorer, wm, z + i, jnp.broadcast_to(goal, (samples,) + goal.shape[1:]))}, rounds)
    m = {k: float(np.median(v)) for k, v in t.items()}
    steps = samples * len_traj
    return {"compile_s": planner.compile_s, "s_per_plan": m["plan"], "s_per_candidate_step": m["plan"] / steps,
            "cdit_per_candidate_step": m["cdit"] / steps, "score_per_candidate_step": m["score"] / steps}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samplers", nargs="+", default=["ddim5", "ddim25"])
    ap.add_argument("--xl", action="store_true", help="CDiT-XL/2 + SD-VAE shapes (an accelerator is advisable)")
    ap.add_argument("--dtype", default="float32", help="CDiT and SD-VAE compute dtype for --xl and --nwm")
    ap.add_argument("--chunk", type=int, default=0, help="candidates per model call (XL: e.g. 120)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--timing-repeats", type=int, default=3, help="timed rounds (medians are reported)")
    ap.add_argument("--breakdown", action="store_true", help="where the time of one plan goes")
    ap.add_argument("--model", default=DEMO_MODEL, help="--breakdown: a world model file")
    ap.add_argument("--num-samples", type=int, default=16, help="--breakdown / --nwm: CEM samples")
    ap.add_argument("--repeats", type=int, default=1, help="--breakdown: rollouts per candidate")
    ap.add_argument("--len-traj", type=int, default=8, help="--breakdown / --nwm: plan steps")
    ap.add_argument("--sampler", default="ddim5", help="--breakdown: the sampler")
    ap.add_argument("--random-lpips", action="store_true", help="--breakdown: random LPIPS weights (same time)")
    ap.add_argument("--nwm", action="store_true", help="NWM's setting (CDiT-S/2 + SD-VAE 224, DDIM 5) per candidate-step")
    a = ap.parse_args()
    dev = jax.devices()[0]
    print(f"backend: {jax.default_backend()} ({dev.device_kind}), {len(jax.devices())} device(s); jax {jax.__version__}; "
          f"medians of {a.timing_repeats} interleaved rounds\n")
    if a.breakdown:
        wm, _ = load_model(a.model)
        cfg = CEMConfig(num_samples=a.num_samples, topk=min(4, a.num_samples), iterations=1, repeats=a.repeats,
                        aggregate="best", len_traj=a.len_traj, sampler=SamplerConfig.parse(a.sampler), chunk=a.chunk,
                        mu=(0.3, 0.0, 0.0), scale=(0.2, 0.2, 0.2))
        print(f"plan breakdown: {a.model}, {a.episodes} episode(s) × {a.num_samples} samples × {a.repeats} repeat(s) × "
              f"{a.len_traj} steps, {cfg.sampler.name}, −LPIPS, final rollout\n")
        print("| part | seconds | note |\n|---|---:|---|")
        for name, v, note in breakdown(wm, cfg, lpips_scorer(a.random_lpips), a.episodes, a.timing_repeats):
            print(f"| {name} | {v:.3f} | {note} |", flush=True)
        return
    if a.nwm:
        r = nwm_setting(a.num_samples, a.len_traj, a.timing_repeats, a.chunk, a.dtype)
        print("| setting | candidates × steps | compile s | s per plan | s per candidate-step | of which CDiT alone | "
              "decode + score alone |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        print(f"| CDiT-S/2 + SD-VAE 224, DDIM 5, −LPIPS, {a.dtype} | {a.num_samples} × {a.len_traj} | {r['compile_s']:.1f} | "
              f"{r['s_per_plan']:.2f} | {r['s_per_candidate_step']:.3f} | {r['cdit_per_candidate_step']:.3f} | "
              f"{r['score_per_candidate_step']:.3f} |")
        print("\nNWM's planner loop beside this, in one process on the same weights: experiments/bench_nwm_plan.py")
        return
    if a.xl and jax.default_backend() == "cpu":
        print("warning: --xl on the CPU takes very long (a DDIM 5 plan is ~20k XL forward passes)")
    wm = vae_model("CDiT-XL/2", a.dtype) if a.xl else small_model()
    name = f"CDiT-XL/2 + SD-VAE, {a.dtype}" if a.xl else "small (CDiT h64 d2, 32×32 pixels)"
    print(f"episodes per plan {a.episodes}; chunk {a.chunk or 'all'}\n")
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
