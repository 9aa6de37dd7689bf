"""`PlanService`: the compiled planner, ranker and rollout behind the HTTP front end, usable
without HTTP. Parsed requests (mwmjax.serve.parsing) in, JSON-ready answers out.

`plan_batch` / `rank_batch` answer up to the largest of `batch_sizes` requests in one planner
call over E episodes, padded to the next compiled size by repeating a request (the copies'
results are dropped). Each episode has its own key (the request's seed) and depends on nothing
else, so a robot gets the plan it would have got alone (tested). The planner and ranker are
compiled at start-up for every size in `batch_sizes`, the rollout for one request and
T = `rollout_steps` (shorter action lists are padded and the extra frames dropped). A model with
non-finite parameters is refused."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.compilation import compiled
from mwmjax.errors import MWMError
from mwmjax.geometry import plan_poses
from mwmjax.model import WorldModel, nonfinite_count
from mwmjax.planning.cem import CEMConfig, Planner, initial_distribution
from mwmjax.planning.rank import RankConfig, Ranker, rank_keys
from mwmjax.planning.rollout import decode_frames, model_image_hw, rollout_jit
from mwmjax.serve.config import ServeConfig
from mwmjax.serve.parsing import RequestParser, encode_jpeg


def _pad(rows: list, size: int) -> list:
    """rows padded to `size` by repeating the first (the copies' results are dropped)."""
    return rows + [rows[0]] * (size - len(rows))


def _episode_key(seed: int):
    """The episode key `cem_plan(..., PRNGKey(seed))` gives its single episode."""
    return jax.random.split(jax.random.PRNGKey(seed), 1)[0]


class PlanService:
    """The compiled planner, ranker and rollout behind the HTTP front end (usable without HTTP).

    `plan_batch` / `rank_batch` take a list of parsed requests (at most `cfg.max_batch`) and
    answer each as if it had been sent alone; `plan` / `rank` / `rollout` serve one request."""

    def __init__(self, wm: WorldModel, cem: CEMConfig, scorer, cfg: ServeConfig = ServeConfig()):
        bad = nonfinite_count((wm.params, wm.tok_params))
        if bad:
            raise MWMError(f"refusing to serve a world model with {bad} non-finite parameter values (NaN or Inf): every "
                           "plan would be NaN. Serve a model saved before its training diverged, or retrain with a lower "
                           "train.lr or a train.clip_norm")
        self.wm, self.cem, self.cfg = wm, dataclasses.replace(cem, keep_latents=False, final_rollout=True), cfg
        self.hw = model_image_hw(wm)
        self.ctx_n = wm.cfg.context_size
        self.parser = RequestParser(self.hw, self.ctx_n, cfg)
        self.spacing = wm.spec.metric_waypoint_spacing
        self.rank_cfg = RankConfig.from_cem(self.cem)
        self.compile_times: dict[str, dict[int, float]] = {"plan": {}, "rank": {}}
        t0 = time.perf_counter()
        img = jnp.zeros((1, self.ctx_n) + self.hw + (3,), jnp.float32)
        self._encode = jax.jit(lambda w, x: w.encode(x)).lower(wm, img).compile()
        ctx = self._encode(wm, img)
        self.latent_shape = tuple(ctx.shape[2:])
        goal = jnp.zeros((1,) + self.hw + (3,), jnp.float32)
        self.mu0, self.scale0 = (np.asarray(a[0]) for a in initial_distribution(wm, self.cem, 1))
        self.planners, self.rankers = {}, {}
        for b in cfg.batch_sizes:
            ctx_b, goal_b = (jax.ShapeDtypeStruct((b,) + a.shape[1:], jnp.float32) for a in (ctx, goal))
            self.planners[b] = Planner(wm, self.cem, scorer, ctx_b, goal_b)
            self.compile_times["plan"][b] = self.planners[b].compile_s
            if cfg.rank_candidates:
                self.rankers[b] = Ranker(wm, self.rank_cfg, scorer, ctx_b, goal_b, cfg.rank_candidates, self.cem.len_traj)
                self.compile_times["rank"][b] = self.rankers[b].compile_s
        t = cfg.rollout_steps
        acts, rel = jnp.zeros((1, t, 3)), jnp.zeros((1, t))
        self._rollout, _ = compiled(rollout_jit, (wm, ctx, acts, rel, jax.random.PRNGKey(0)), sampler=self.cem.sampler,
                                      context=self.cem.context, return_all=True)
        self._decode = jax.jit(lambda w, z: decode_frames(w, z)).lower(wm, jnp.zeros((1, t) + self.latent_shape)).compile()
        self._decode1 = jax.jit(lambda w, z: decode_frames(w, z)).lower(wm, jnp.zeros((1,) + self.latent_shape)).compile()
        self.compile_s = time.perf_counter() - t0
        self.served = 0

    # ---- validation (handler threads; see RequestParser)
    def parse_plan(self, fields: dict) -> dict:
        return self.parser.plan(fields)

    def parse_rank(self, fields: dict) -> dict:
        return self.parser.rank(fields, self.cem.len_traj)

    def parse_rollout(self, fields: dict) -> dict:
        return self.parser.rollout(fields)

    # ---- compute (the worker thread)
    def _episodes(self, reqs: list[dict]):
        """Parsed requests -> (compiled size B, the requests padded to B, context latents (B, ...), goals (B, ...))."""
        b = self.cfg.padded_size(len(reqs))
        rows = _pad(reqs, b)
        ctx = jnp.concatenate([self._encode(self.wm, jnp.asarray(r["context"][None])) for r in rows])
        goal = jnp.asarray(np.stack([r["goal"] for r in rows]))
        return b, rows, ctx, goal

    def plan_batch(self, reqs: list[dict]) -> list[dict]:
        t0 = time.perf_counter()
        b, rows, ctx, goal = self._episodes(reqs)
        mu = np.stack([self.mu0 if r["mu"] is None else r["mu"] for r in rows])
        scale = np.stack([self.scale0 if r["scale"] is None else r["scale"] for r in rows])
        keys = jnp.stack([_episode_key(r["seed"]) for r in rows])
        res = self.planners[b](self.wm, ctx, goal, keys, mu=mu, scale=scale)
        frames = [np.asarray(self._decode1(self.wm, res.terminal[i:i + 1]))[0] for i in range(len(reqs))]
        r = jax.device_get(res._replace(latents=None, terminal=None))
        poses = np.asarray(plan_poses(r.positions, r.deltas, self.spacing))
        dt = 1000 * (time.perf_counter() - t0)
        return [{"deltas": r.deltas[i].tolist(), "waypoints": r.positions[i].tolist(), "poses": poses[i].tolist(),
                 "yaw": float(r.yaw[i]), "score": float(r.score[i]), "best_score": float(r.best_score[i]),
                 "mu": r.mu[i].tolist(), "std": r.std[i].tolist(),
                 "terminal_frame": encode_jpeg(frames[i], self.cfg.jpeg_quality),
                 "units": {"deltas": "normalised model actions", "waypoints": "dataset spacing units",
                           "poses": "metres, radians, current robot frame (x forward, y left)"},
                 "batch": {"requests": len(reqs), "padded_to": b}, "timing_ms": {"plan": dt}} for i in range(len(reqs))]

    def plan(self, req: dict) -> dict:
        return self.plan_batch([req])[0]

    def rank_batch(self, reqs: list[dict]) -> list[dict]:
        t0 = time.perf_counter()
        b, rows, ctx, goal = self._episodes(reqs)
        n_max, rep = self.cfg.rank_candidates, self.rank_cfg.repeats
        cands, steps, keys = [], [], []
        for r in rows:
            n = len(r["steps"])
            cands.append(np.concatenate([r["candidates"], np.repeat(r["candidates"][:1], n_max - n, axis=0)]))
            steps.append(np.concatenate([r["steps"], np.repeat(r["steps"][:1], n_max - n)]))
            k = rank_keys(jax.random.PRNGKey(r["seed"]), 1, rep, n)[0]  # the keys rank() gives these n candidates
            keys.append(jnp.concatenate([k, jnp.repeat(k[:, :1], n_max - n, axis=1)], axis=1))
        res = self.rankers[b](self.wm, ctx, goal, jnp.asarray(np.stack(cands)), jnp.stack(keys), n_steps=np.stack(steps))
        res = jax.device_get(res._replace(latents=None))
        dt = 1000 * (time.perf_counter() - t0)
        out = []
        for i, r in enumerate(reqs):
            n = len(r["steps"])
            sc = res.scores[i, :n]
            best = int(np.argmax(sc))
            deltas = r["candidates"][best, :r["steps"][best]]
            way = res.positions[i, best, :r["steps"][best]]
            poses = np.asarray(plan_poses(way, deltas, self.spacing))
            out.append({"scores": sc.tolist(), "best": best, "best_score": float(sc[best]), "best_waypoints": way.tolist(),
                        "best_poses": poses.tolist(), "repeats": rep, "batch": {"requests": len(reqs), "padded_to": b},
                        "timing_ms": {"rank": dt}})
        return out

    def rank(self, req: dict) -> dict:
        return self.rank_batch([req])[0]

    def rollout(self, req: dict) -> dict:
        t0 = time.perf_counter()
        wm, t = self.wm, self.cfg.rollout_steps
        n = len(req["actions"])
        acts = np.zeros((1, t, 3), np.float32)
        acts[0, :n] = req["actions"]
        rel = np.full((1, t), req["rel_t"][-1], np.float32)
        rel[0, :n] = req["rel_t"]
        ctx = self._encode(wm, jnp.asarray(req["context"][None]))
        z = self._rollout(wm, ctx, jnp.asarray(acts), jnp.asarray(rel), jax.random.PRNGKey(req["seed"]))
        frames = np.asarray(self._decode(wm, z))[0, :n]
        return {"frames": [encode_jpeg(f, self.cfg.jpeg_quality) for f in frames],
                "timing_ms": {"rollout": 1000 * (time.perf_counter() - t0)}}

    def rollout_batch(self, reqs: list[dict]) -> list[dict]:
        return [self.rollout(r) for r in reqs]

    def health(self) -> dict:
        c = self.cem
        return {"image_size": list(self.hw), "context_size": self.ctx_n, "latent_shape": list(self.latent_shape),
                "dataset": self.wm.dataset, "rollout_steps": self.cfg.rollout_steps, "compile_s": self.compile_s,
                "compile_s_by_batch": {k: {str(b): v for b, v in d.items()} for k, d in self.compile_times.items()},
                "batch_sizes": list(self.cfg.batch_sizes), "batch_window_ms": self.cfg.batch_window_ms,
                "rank_candidates": self.cfg.rank_candidates,
                "planner": {"num_samples": c.num_samples, "topk": c.topk, "iterations": c.iterations, "repeats": c.repeats,
                            "aggregate": c.aggregate, "len_traj": c.len_traj, "sampler": c.sampler.name},
                "served": self.served, "preprocess": self.cfg.preprocess}
