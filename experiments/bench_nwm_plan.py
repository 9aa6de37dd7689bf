"""CEM on NWM's setting, ours against NWM's planner loop, side by side in one process.

    pip install -e ".[bench]"                     # PyTorch (CPU wheel) and diffusers (the SD-VAE NWM uses)
    git clone https://github.com/facebookresearch/nwm ../nwm
    python experiments/bench_nwm_plan.py --nwm-repo ../nwm                    # 2 candidates x 8 steps
    python experiments/bench_nwm_plan.py --nwm-repo ../nwm --num-samples 4 --rounds 3

The setting: CDiT-S/2 on 28×28×4 latents, the SD-VAE at 224×224, DDIM 5, one CEM iteration of
N candidates × L steps for one episode, −LPIPS (AlexNet) of the terminal frame against the goal,
no final rollout; random weights, the same in both frameworks.

NWM's side is its planner loop as `planning_eval.py` writes it (`generate_actions`,
`autoregressive_rollout`, `isolated_nwm_infer.model_forward_wrapper`): every prediction step
VAE-encodes the candidates' 4 context frames (a `latent_dist.sample()`), runs NWM's own
`create_diffusion("ddim5").ddim_sample_loop` over the CDiT, decodes and clips the frame; after L
steps LPIPS scores the last frames and the top k refit μ, σ. It runs with the modules NWM uses:
diffusers' `AutoencoderKL`, the CDiT of experiments/torch_cdit.py (NWM's architecture and key
names, proven equal to NWM's forward by experiments/bench_vs_torch.py) and lpips' AlexNet
network, written out below (the lpips package needs torchvision). Before timing, the script
checks that the three torch networks compute what ours compute on the same weights. NWM's
planner runs the CDiT under `torch.compile` on a GPU; here it runs eagerly on the CPU.

Our side is `planning.cem.Planner` for the same setting, plus encoding the episode's 4 context images once
(our rollouts stay in latent space), with the CDiT and the SD-VAE in each of `--dtypes`. That
once-a-plan encoding weighs 1/(N·L) per candidate-step: `--more-samples` times our planner again
at a larger N, beside NWM's prediction step at that N (its three parts, each timed alone; every
candidate of NWM's re-encodes its own context). The two are timed interleaved (ours, NWM's, ours,
...), so load from other jobs hits both alike; the table gives seconds per candidate-step (plan seconds /
(N × L)) and NWM's ÷ ours.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import lpips as L
from mwmjax.checkpoints import diffusers
from mwmjax.diffusion import SamplerConfig
from mwmjax.planning.cem import CEMConfig, Planner
from mwmjax.planning.rollout import decode_frames
from mwmjax.planning.scorers import LPIPSScorer
from mwmjax.tokenizer import tokenizer_decode, tokenizer_encode

# `python experiments/bench_nwm_plan.py` puts experiments/ on sys.path, not the repository root
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.bench_plan import cdit_calls, interleaved, random_lpips, vae_model  # noqa: E402
from experiments.bench_vs_torch import torch_cdit  # noqa: E402

IMAGE = 224
ALEX = ((3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1))


def _torch():
    try:
        import torch
    except ImportError as e:
        raise SystemExit('bench_nwm_plan needs PyTorch: pip install -e ".[bench]"') from e
    return torch


def _nchw(a: np.ndarray):
    """(..., H, W, C) numpy -> a torch (..., C, H, W) tensor."""
    return _torch().from_numpy(np.ascontiguousarray(np.moveaxis(a, -1, -3)))


def _nwm_diffusion(repo: Path):
    """NWM's `create_diffusion` from a checkout of its repository."""
    if not (repo / "diffusion" / "gaussian_diffusion.py").is_file():
        raise SystemExit(f"--nwm-repo {repo}: no diffusion/gaussian_diffusion.py there; "
                         "git clone https://github.com/facebookresearch/nwm and pass its folder")
    sys.path.insert(0, str(repo))
    from diffusion import create_diffusion

    return create_diffusion


def torch_lpips(params: dict):
    """lpips.LPIPS(net="alex") in eval mode, weights from our LPIPS tree: torchvision's AlexNet
    features cut after each ReLU, unit-normalised, squared difference, the 1×1 `lin` layers,
    spatial mean, summed over the five layers. forward(a, b): (B, 3, H, W) in [-1, 1] -> (B,)."""
    torch = _torch()
    from torch import nn

    class LPIPS(nn.Module):
        def __init__(self):
            super().__init__()
            self.convs = nn.ModuleList(nn.Conv2d(i, o, k, stride=s, padding=p) for i, o, k, s, p in ALEX)
            self.lins = nn.ModuleList(nn.Conv2d(o, 1, 1, bias=False) for _, o, _, _, _ in ALEX)
            self.register_buffer("shift", torch.tensor(L.SHIFT)[None, :, None, None])
            self.register_buffer("scale", torch.tensor(L.SCALE)[None, :, None, None])

        def feats(self, x):
            x, out = (x - self.shift) / self.scale, []
            for i, conv in enumerate(self.convs):
                if i in (1, 2):  # torchvision's MaxPool2d(3, 2) before the 2nd and 3rd convolutions
                    x = nn.functional.max_pool2d(x, 3, 2)
                x = torch.relu(conv(x))
                out.append(x / (torch.sqrt(torch.sum(x * x, dim=1, keepdim=True)) + L.NORM_EPS))
            return out

        def forward(self, a, b):
            d = 0
            for lin, fa, fb in zip(self.lins, self.feats(a), self.feats(b)):
                d = d + lin((fa - fb) ** 2).mean(dim=(2, 3))
            return d.flatten()

    m = LPIPS().eval()
    with torch.no_grad():
        for conv, lin, p, w in zip(m.convs, m.lins, params["net"], params["lin"]):
            conv.weight.copy_(torch.from_numpy(np.array(np.transpose(np.asarray(p["kernel"]), (3, 2, 0, 1)), np.float32)))
            conv.bias.copy_(torch.from_numpy(np.array(p["bias"], np.float32)))
            lin.weight.copy_(torch.from_numpy(np.array(w, np.float32).reshape(1, -1, 1, 1)))
    return m


def torch_models(wm, lpips_params):
    """(CDiT, AutoencoderKL, LPIPS) in torch with our world model's and LPIPS's weights."""
    torch = _torch()
    from diffusers.models import AutoencoderKL

    vcfg = wm.tok_cfg.vae
    kw = {k: v for k, v in diffusers.diffusers_config(vcfg, IMAGE).items() if not k.startswith("_")}
    ae = AutoencoderKL(**kw).eval()
    ae.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in diffusers.to_diffusers_state_dict(wm.tok_params).items()})
    return torch_cdit(wm.params, wm.cfg), ae, torch_lpips(lpips_params)


def check_same_networks(wm, lpips_params, model, ae, lp) -> dict:
    """Max relative |torch − ours| of the CDiT, the VAE decoder and LPIPS on random inputs;
    SystemExit unless each is within 1e-3 (float32 sums in another order)."""
    torch = _torch()
    rng = np.random.default_rng(3)
    c = wm.cfg
    s, ch = c.input_size, c.in_channels
    x = rng.normal(size=(2, s, s, ch)).astype(np.float32)
    xc = rng.normal(size=(2, c.context_size, s, s, ch)).astype(np.float32)
    y, t, r = rng.normal(size=(2, 3)).astype(np.float32), np.array([10, 500]), np.full((2,), 1 / 128, np.float32)
    a, b = (rng.uniform(-1, 1, (2, IMAGE, IMAGE, 3)).astype(np.float32) for _ in range(2))
    from mwmjax import cdit

    ours = {
        "CDiT": np.moveaxis(np.asarray(jax.jit(cdit.apply, static_argnums=1)(wm.params, c, x, t, y, xc, r)), -1, 1),
        "VAE decode": np.moveaxis(np.asarray(jax.jit(tokenizer_decode, static_argnums=1)(wm.tok_params, wm.tok_cfg, x)), -1, 1),
        "LPIPS": np.asarray(jax.jit(L.lpips, static_argnums=1)(lpips_params, L.LPIPSConfig(), a, b)),
    }
    with torch.inference_mode():
        theirs = {
            "CDiT": model(_nchw(x), torch.from_numpy(t), torch.from_numpy(y), _nchw(xc), torch.from_numpy(r)).numpy(),
            "VAE decode": ae.decode(_nchw(x) / wm.tok_cfg.vae.scaling_factor).sample.numpy(),
            "LPIPS": lp(_nchw(a), _nchw(b)).numpy(),
        }
    err = {k: float(np.abs(ours[k] - theirs[k]).max() / max(np.abs(theirs[k]).max(), 1e-30)) for k in ours}
    bad = {k: v for k, v in err.items() if not v < 1e-3}
    if bad:
        raise SystemExit(f"torch and ours differ on the same weights ({bad}); refusing to time them")
    return err


def nwm_plan(models, create_diffusion, obs, goal, samples: int, len_traj: int, topk: int, seed: int):
    """NWM's `generate_actions` for one episode, one CEM iteration, no final rollout.

    obs: (1, 4, 3, H, W), goal: (1, 3, H, W) in [-1, 1] -> (μ, σ) after the refit. Action
    normalisation and yaw bookkeeping are elementwise on (N, L, 3) and omitted.
    """
    torch = _torch()
    model, ae, lp = models
    diffusion = create_diffusion("ddim5")
    g = torch.Generator().manual_seed(seed)
    mu, sigma = torch.zeros(3), torch.ones(3)
    sample = torch.randn(samples, 3, generator=g) * sigma + mu
    deltas = torch.cat([sample[:, None, :2].repeat(1, len_traj, 1), torch.zeros(samples, len_traj, 1)], dim=-1)
    deltas[:, -1, -1] += sample[:, -1] * np.pi
    curr = obs.repeat(samples, 1, 1, 1, 1)
    num_cond = curr.shape[1]
    for i in range(len_traj):  # autoregressive_rollout -> model_forward_wrapper
        b, t = curr.shape[:2]
        x = ae.encode(curr.flatten(0, 1)).latent_dist.sample(generator=g).mul_(0.18215).unflatten(0, (b, t))
        z = torch.randn(b, 4, x.shape[-2], x.shape[-1], generator=g)
        kwargs = dict(y=deltas[:, i], x_cond=x[:, :num_cond], rel_t=torch.full((b,), 1 / 128))
        lat = diffusion.ddim_sample_loop(model.forward, z.shape, z, clip_denoised=False, model_kwargs=kwargs, progress=False,
                                         device=torch.device("cpu"))
        pred = torch.clip(ae.decode(lat / 0.18215).sample, -1.0, 1.0)
        curr = torch.cat([curr, pred[:, None]], dim=1)[:, 1:]
    loss = lp(pred, goal.repeat(samples, 1, 1, 1))
    top = deltas[torch.argsort(loss)[:topk]][:, -1]
    return top.mean(0), top.std(0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nwm-repo", type=Path, required=True, help="a checkout of facebookresearch/nwm")
    ap.add_argument("--num-samples", type=int, default=2, help="CEM candidates N (>= 2)")
    ap.add_argument("--more-samples", type=int, default=8,
                    help="a larger N at which our planner and NWM's step parts are also timed (0: none)")
    ap.add_argument("--len-traj", type=int, default=8, help="plan steps L")
    ap.add_argument("--rounds", type=int, default=2, help="timed rounds (after one untimed call each)")
    ap.add_argument("--dtypes", nargs="+", default=["float32"], choices=["float32", "bfloat16"],
                    help="compute dtypes of our CDiT and SD-VAE, one row each "
                         "(NWM's loop runs float32 on a CPU: its autocast is CUDA's)")
    a = ap.parse_args(argv)
    create_diffusion = _nwm_diffusion(a.nwm_repo.resolve())
    torch = _torch()
    torch.set_num_threads(os.cpu_count() or 1)

    wm = vae_model("CDiT-S/2")
    lpips_params = random_lpips()
    models = torch_models(wm, lpips_params)
    err = check_same_networks(wm, lpips_params, *models)
    print("same networks, max relative |torch − ours|: " + ", ".join(f"{k} {v:.1e}" for k, v in err.items()))

    rng = np.random.default_rng(0)
    c, L = wm.cfg.context_size, a.len_traj
    obs = rng.uniform(-1, 1, (1, c, IMAGE, IMAGE, 3)).astype(np.float32)
    goal = rng.uniform(-1, 1, (1, IMAGE, IMAGE, 3)).astype(np.float32)
    scorer = LPIPSScorer(lpips_params)
    # (E, 4, H, W, 3) -> latents
    encode = jax.jit(lambda p, tc, x: jax.vmap(lambda f: tokenizer_encode(p, tc, f))(x), static_argnums=1)
    ctx = encode(wm.tok_params, wm.tok_cfg, jnp.asarray(obs))

    def in_dtype(dt):  # the CDiT and the SD-VAE computing in dt
        return wm.replace(cfg=dataclasses.replace(wm.cfg, dtype=dt), tok_cfg=dataclasses.replace(wm.tok_cfg, dtype=dt))
    sizes = [a.num_samples] + ([a.more_samples] if a.more_samples > a.num_samples else [])
    compile_s, planners = {}, {}
    for n in sizes:
        cfg = CEMConfig(num_samples=n, topk=max(2, n // 2), iterations=1, repeats=1, len_traj=L,  # the refit takes a std
                        sampler=SamplerConfig("ddim", 5), final_rollout=False)
        for dt in a.dtypes:
            m = in_dtype(dt)
            t0 = time.perf_counter()
            planners[n, dt] = m, Planner(m, cfg, scorer, ctx, jnp.asarray(goal))
            compile_s[f"{dt} N={n}"] = time.perf_counter() - t0

    def ours(n, dt):
        m, planner = planners[n, dt]

        def run(i):
            ctx = encode(m.tok_params, m.tok_cfg, jnp.asarray(obs))
            return planner(m, ctx, jnp.asarray(goal), jax.random.PRNGKey(i)).deltas
        return run

    def theirs(i):
        n = a.num_samples
        with torch.inference_mode():
            return nwm_plan(models, create_diffusion, _nchw(obs), _nchw(goal), n, L, max(2, n // 2), i)

    # The parts of one of NWM's prediction steps for n candidates, our rollout's CDiT forwards
    # alone (bench_plan.cdit_calls: a scan of 5 L forwards at N rows) and the rest of our plan.
    model, ae, _ = models

    def nwm_parts(n):
        frames = _nchw(np.repeat(obs[0], n, axis=0))
        lat = torch.from_numpy(np.asarray(rng.normal(size=(n, 4, 28, 28)), np.float32))
        cond = lat[:, None].repeat(1, c, 1, 1, 1)
        y, rel = torch.zeros(n, 3), torch.full((n,), 1 / 128)

        def part(fn):
            def run(i):
                with torch.inference_mode():
                    return fn()
            return run
        return {
            f"NWM: VAE-encode the 4 context frames, N={n}": part(lambda: ae.encode(frames).latent_dist.sample()),
            f"NWM: 5 CDiT forwards, N={n}": part(lambda: [model(lat, torch.full((n,), t), y, cond, rel)
                                                        for t in (999, 799, 599, 399, 199)]),
            f"NWM: VAE-decode the frame, N={n}": part(lambda: ae.decode(lat).sample),
        }

    n0 = a.num_samples
    z = jnp.asarray(rng.normal(size=(n0, 28, 28, 4)), jnp.float32)
    goals = jnp.broadcast_to(jnp.asarray(goal), (n0,) + goal.shape[1:])
    score = jax.jit(lambda s, m, z, g: s(z, decode_frames(m, z), None, None, s.prepare(g)))
    own = {}
    for dt in a.dtypes:
        m = in_dtype(dt)
        own[f"ours: CDiT forwards alone ({dt})"] = cdit_calls(m, n0, 5 * L)
        own[f"ours: decode + −LPIPS of the terminal frame, ÷ L ({dt})"] = lambda i, m=m: score(scorer, m, z + i, goals)
        own[f"ours: encode the 4 context images once a plan, ÷ N·L ({dt})"] = (
            lambda i, m=m: encode(m.tok_params, m.tok_cfg, jnp.asarray(obs)))
    mine = {(n, dt): ours(n, dt) for n in sizes for dt in a.dtypes}
    parts_of = {n: nwm_parts(n) for n in sizes}
    parts = {k: f for n in sizes for k, f in parts_of[n].items()}
    fns = {**{f"ours {k}": f for k, f in mine.items()}, "NWM": theirs, **parts, **own}
    times = {k: np.array(v) for k, v in interleaved(fns, a.rounds).items()}  # one untimed call each, then rounds in turn

    # seconds per candidate-step
    nwm = times["NWM"] / (n0 * L)
    nwm_sum = {n: sum(times[k] for k in parts_of[n]) / n for n in sizes}  # one step of n candidates, per candidate
    compiled = ", ".join(f"{k} {v:.1f} s" for k, v in compile_s.items())
    print(f"\nCEM, CDiT-S/2 + SD-VAE {IMAGE}, DDIM 5, N candidates × {L} steps, −LPIPS, {a.rounds} rounds "
          f"interleaved; torch {torch.__version__} ({torch.get_num_threads()} threads), jax {jax.__version__} on "
          f"{jax.devices()[0].device_kind}; our compile ({compiled}) not included\n")
    print("| planner | N | s per candidate-step, min | median | NWM ÷ ours, min | median |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| NWM's loop (PyTorch, eager, float32) | {n0} | {nwm.min():.3f} | {statistics.median(nwm):.3f} | | |")
    for n in sizes:
        ref, what = (nwm, "loop") if n == n0 else (nwm_sum[n], "step parts")
        if n != n0:
            print(f"| NWM's step parts, summed (float32) | {n} | {ref.min():.3f} | {statistics.median(ref):.3f} | | |")
        for dt in a.dtypes:
            o = times[f"ours {(n, dt)}"] / (n * L)
            print(f"| ours, {dt} (`planning.cem.Planner`) vs NWM's {what} | {n} | {o.min():.3f} | {statistics.median(o):.3f} | "
                  f"{ref.min() / o.min():.1f} | {statistics.median(ref) / statistics.median(o):.1f} |")
    print(f"\n| part, per candidate-step (N={n0} unless named) | s, min | median |\n|---|---:|---:|")
    for n in sizes:
        for k in parts_of[n]:
            print(f"| {k} | {(times[k] / n).min():.3f} | {statistics.median(times[k] / n):.3f} |")
    per_own = {k: times[k] / (n0 * L) for k in own}
    for k, v in per_own.items():
        print(f"| {k} | {v.min():.3f} | {statistics.median(v):.3f} |")


if __name__ == "__main__":
    main()
