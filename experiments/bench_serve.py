"""Batched serving: N robots sending /plan at once against the same N sent one after another,
over HTTP on 127.0.0.1 (Markdown table).

    python experiments/bench_serve.py                # the demo model, its CEM (16 samples x 8 steps,
                                                     # DDIM 5, -LPIPS), 8 robots
    python experiments/bench_serve.py --quick        # a tiny random model: a smoke run in seconds

Rounds alternate "in turn" and "together" in one process, so a shared machine slows both alike;
the ratio of the medians is the figure (target <= 0.5). Prints the compile seconds per batch size.
"""

from __future__ import annotations

import argparse
import base64
import json
import threading
import time
import urllib.request

import cv2
import jax
import numpy as np

from mwmjax import cdit
from mwmjax.diffusion import SamplerConfig
from mwmjax.model import WorldModel, load_model
from mwmjax.planning.cem import CEMConfig
from mwmjax.planning.scorers import PixelScorer, default_scorer
from mwmjax.serve.config import ServeConfig
from mwmjax.serve.server import Server
from mwmjax.serve.service import PlanService
from mwmjax.tokenizer import pixel_tokenizer

DEMO_MODEL = "mwmjax/assets/demo/stage1.safetensors"
DEMO_CEM = CEMConfig(num_samples=16, topk=4, iterations=1, repeats=1, aggregate="best", len_traj=8,
                     sampler=SamplerConfig("ddim", 5))


def tiny_model() -> WorldModel:
    cfg = cdit.CDiTConfig(input_size=8, patch_size=2, in_channels=12, hidden_size=32, depth=1, num_heads=2, context_size=4)
    shapes = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: jax.numpy.asarray(rng.normal(0, 0.05, s.shape), np.float32), shapes)
    return WorldModel(params, cfg, {}, pixel_tokenizer(space_to_depth=2, pool=2), "sim")


def _jpeg(rng, hw) -> str:
    img = rng.integers(0, 255, tuple(hw) + (3,), dtype=np.uint8)
    return base64.b64encode(cv2.imencode(".jpg", img)[1].tobytes()).decode()


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url + "/plan", data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=600) as r:
        return json.loads(r.read())


def in_turn(url: str, bodies: list[dict]) -> float:
    t0 = time.perf_counter()
    for b in bodies:
        _post(url, b)
    return time.perf_counter() - t0


def together(url: str, bodies: list[dict]) -> tuple[float, list[dict]]:
    out: list = [None] * len(bodies)
    threads = [threading.Thread(target=lambda i=i, b=b: out.__setitem__(i, _post(url, b))) for i, b in enumerate(bodies)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return time.perf_counter() - t0, out


def run(quick: bool, robots: int, rounds: int, model: str, window_ms: float, log=print) -> dict:
    if quick:
        wm, cem, scorer = tiny_model(), CEMConfig(num_samples=6, topk=2, iterations=1, repeats=1, len_traj=2,
                                                  sampler=SamplerConfig("ddim", 2), mu=(0.2, 0, 0), scale=(0.2, 0.2, 0.2)), \
            PixelScorer()
    else:
        wm, _ = load_model(model)
        cem = DEMO_CEM
        try:
            scorer = default_scorer()
        except Exception:  # no cached LPIPS weights: the pixel scorer (a lower bound on the scoring cost)
            scorer = PixelScorer()
    sizes = tuple(sorted({1, robots}))
    cfg = ServeConfig(port=0, batch_sizes=sizes, batch_window_ms=window_ms, queue_size=max(8, 2 * robots), rank_candidates=0)
    svc = PlanService(wm, cem, scorer, cfg)
    srv = Server(svc).start()
    rng = np.random.default_rng(0)
    bodies = [{"context": [_jpeg(rng, svc.hw) for _ in range(svc.ctx_n)], "goal": _jpeg(rng, svc.hw), "seed": i}
              for i in range(robots)]
    try:
        in_turn(srv.url, bodies[:1])  # warm-up (first-call allocations)
        together(srv.url, bodies)
        seq, par, batched = [], [], []
        for _ in range(rounds):
            seq.append(in_turn(srv.url, bodies))
            dt, res = together(srv.url, bodies)
            par.append(dt)
            batched.append(max(r["batch"]["requests"] for r in res))
    finally:
        srv.shutdown()
    return {"compile": svc.compile_times["plan"], "compile_s": svc.compile_s, "in_turn_s": float(np.median(seq)),
            "together_s": float(np.median(par)), "largest_batch": int(max(batched)), "robots": robots,
            "model": "tiny random CDiT (h32 d1)" if quick else model, "cem": cem}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a tiny random model (smoke run)")
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--model", default=DEMO_MODEL)
    ap.add_argument("--window-ms", type=float, default=ServeConfig().batch_window_ms)
    a = ap.parse_args(argv)
    r = run(a.quick, a.robots, a.rounds, a.model, a.window_ms)
    c = r["cem"]
    print(f"backend: {jax.default_backend()}; jax {jax.__version__}; model {r['model']}; CEM {c.num_samples} samples × "
          f"{c.len_traj} steps, {c.sampler.name}; batching window {a.window_ms:g} ms; medians of {a.rounds} rounds\n")
    print("compile at start-up: " + ", ".join(f"batch {b} {s:.1f} s" for b, s in r["compile"].items())
          + f" (service total {r['compile_s']:.1f} s)\n")
    print("| robots | in turn (s) | together (s) | together ÷ in turn | largest batch |")
    print("|---:|---:|---:|---:|---:|")
    print(f"| {r['robots']} | {r['in_turn_s']:.2f} | {r['together_s']:.2f} | {r['together_s'] / r['in_turn_s']:.2f} | "
          f"{r['largest_batch']} |")
    return r


if __name__ == "__main__":
    main()
