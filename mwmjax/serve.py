"""A robot-facing inference service over HTTP (standard library only: http.server).

Endpoints (JSON responses; localhost by default):

    GET  /health   -> {"status": "ok", "image_size": [H, W], "context_size": n, "queue_depth": q, ...}
    POST /plan     -> the CEM plan towards a goal image
    POST /rollout  -> predicted frames for a given action sequence
    POST /rank     -> scores of given candidate action sequences and the best of them

Request bodies are either JSON with base64-encoded images or multipart/form-data with image
files. Images are JPEG (or PNG) at exactly the model's image size, RGB, unless the server runs
with `preprocess=True` (NWM's transform: centre-crop to 4:3 and resize any size).

/plan, JSON:   {"context": [<b64>, ... n frames, oldest first], "goal": <b64>,
                "seed": 0, "mu": [dx, dy, yaw], "scale": [dx, dy, yaw]}         (seed, mu, scale optional)
      multipart: files "context" (n parts, oldest first) and "goal"; optional text fields
                "seed", "mu", "scale" (JSON lists)
   -> {"deltas": (L, 3) normalised per-step model actions, "waypoints": (L, 2) NWM positions in
       spacing units, "poses": (L, 3) metres and radians in the current robot frame,
       "yaw": final yaw, "score": −LPIPS of the plan's predicted terminal frame to the goal,
       "best_score", "terminal_frame": <b64 JPEG>, "timing_ms": {"queue", "plan", "total"}}
/rank, JSON:   {"context": [...], "goal": <b64>, "candidates": [[[dx, dy, dyaw], ...], ...], "seed": 0}
                (1..rank_candidates candidates of 1..L normalised per-step actions each; multipart:
                files "context", "goal", text field "candidates" (JSON))
   -> {"scores": (N,), "best": index, "best_score", "best_waypoints", "best_poses", "timing_ms"}
/rollout, JSON: {"context": [...], "actions": [[dx, dy, dyaw], ...] (1..T normalised model
                actions, one per predicted frame), "rel_t": 0.0078125 or a list, "seed": 0}
      multipart: files "context"; text field "actions" (JSON), optional "rel_t", "seed"
   -> {"frames": [<b64 JPEG>, ...], "timing_ms": {...}}

Batching: the worker takes the first waiting request and gathers the /plan (or /rank) requests
that arrive within `batch_window_ms` of it, up to the largest of `batch_sizes`, into one planner
call over E episodes, padded to the next compiled size (by repeating a request; the copies'
results are dropped). Each episode has its own key (the request's seed) and depends on nothing
else, so a robot gets the plan it would have got alone (tested), with its own timing. The planner
and ranker are compiled at start-up for every size in `batch_sizes` (the rollout for one request
and T = `rollout_steps`; shorter action lists are padded and the extra frames dropped).
Requests are validated in their handler thread and queued for the single worker thread (a
bounded queue), so /health always answers at once. A bad request gets a 4xx JSON
{"error": message}; an unexpected failure a 500; the server keeps serving either way. Answers are
strict JSON (RFC 8259): a non-finite number (NaN, ±Inf) is written as null.

Clients are bounded. Each connection has a thread; beyond `max_connections` open ones a new
connection is answered 503 at once and closed. A whole request, headers and body, must arrive
within `read_timeout_s` (a deadline over all its reads, so trickled bytes do not extend it; a
stalled body gets a 408), and an answer be taken within it; a kept-alive connection idle for
`idle_timeout_s` between requests is closed. With `token` set, every endpoint but GET /health
needs "Authorization: Bearer <token>" (compared in constant time; 401 otherwise). A host other
machines can reach needs a token, or `insecure=True` (`check_host`); TLS belongs in a reverse
proxy in front of a loopback-bound service. A model with non-finite parameters is refused.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hmac
import io
import ipaddress
import json
import logging
import queue
import socket
import sys
import threading
import time
from email.parser import BytesParser
from email.policy import HTTP
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.compilation import compiled
from mwmjax.data.transforms import decode_bgr, encode_image, preprocess_bgr, to_uint8, to_unit_range
from mwmjax.errors import MWMError
from mwmjax.files import jsonable
from mwmjax.geometry import plan_poses
from mwmjax.model import WorldModel, nonfinite_count
from mwmjax.planning.cem import CEMConfig, Planner, initial_distribution
from mwmjax.planning.rank import RankConfig, Ranker, rank_keys
from mwmjax.planning.rollout import REL_T_SCALE, decode_frames, model_image_hw, rollout_jit

log = logging.getLogger("mwmjax.serve")


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (see Server.port)
    max_body_bytes: int = 16 * 2**20
    rollout_steps: int = 8  # T the rollout endpoint is compiled for
    queue_size: int = 8  # requests waiting for the worker beyond which /plan and /rollout answer 503
    request_timeout_s: float = 600.0
    preprocess: bool = False  # accept any image size (NWM's crop + resize) instead of exactly the model's
    jpeg_quality: int = 90
    seed: int = 0
    batch_window_ms: float = 10.0  # how long the worker waits for more requests to batch with the first
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8)  # episode counts the planner is compiled for; the largest is the max batch
    rank_candidates: int = 8  # N the /rank endpoint is compiled for (fewer are padded); 0 turns /rank off
    read_timeout_s: float = 30.0  # a whole request (headers and body) must arrive within it, an answer be taken within it
    idle_timeout_s: float = 10.0  # a kept-alive connection waiting longer for its next request is closed
    max_connections: int = 128  # open connections beyond which a new one is answered 503 at once and closed
    token: str | None = dataclasses.field(default=None, repr=False)  # required as "Authorization: Bearer <token>"
    insecure: bool = False  # allow a non-loopback host without a token

    def __post_init__(self):
        if self.rollout_steps < 1 or self.queue_size < 1 or self.max_body_bytes < 1 or self.max_connections < 1:
            raise MWMError("ServeConfig: rollout_steps, queue_size, max_body_bytes and max_connections must be >= 1")
        if not (self.read_timeout_s > 0 and self.idle_timeout_s > 0):  # also refuses NaN
            raise MWMError(f"ServeConfig: read_timeout_s and idle_timeout_s must be > 0 seconds, got "
                           f"{self.read_timeout_s} and {self.idle_timeout_s}")
        if self.token is not None and (not self.token or not all("!" <= ch <= "~" for ch in self.token)):
            raise MWMError("the service token (--token or MWM_SERVE_TOKEN) must be a non-empty string of printable "
                           "ASCII without spaces, e.g. from `python -c 'import secrets; print(secrets.token_urlsafe())'`")
        if not self.batch_sizes or min(self.batch_sizes) < 1 or list(self.batch_sizes) != sorted(set(self.batch_sizes)):
            raise MWMError(f"ServeConfig.batch_sizes must be increasing positive integers, got {self.batch_sizes}")
        if self.batch_window_ms < 0 or self.rank_candidates < 0:
            raise MWMError("ServeConfig: batch_window_ms and rank_candidates must be >= 0")

    @property
    def max_batch(self) -> int:
        return self.batch_sizes[-1]

    def padded_size(self, n: int) -> int:
        """The smallest compiled batch size that holds n requests."""
        return next(b for b in self.batch_sizes if b >= n)


class RequestError(Exception):
    """A client error: HTTP status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


# ============================================================================ request parsing
def parse_body(content_type: str, body: bytes) -> dict:
    """JSON or multipart/form-data -> {field: value}; multipart fields are bytes (files and
    text), repeated fields become lists."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    if ctype in ("application/json", ""):
        try:
            data = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RequestError(400, f"body is not valid JSON: {e}") from None
        if not isinstance(data, dict):
            raise RequestError(400, "the JSON body must be an object")
        return data
    if ctype == "multipart/form-data":
        msg = BytesParser(policy=HTTP).parsebytes(b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body)
        if not msg.is_multipart():
            raise RequestError(400, "malformed multipart/form-data body (check the boundary)")
        fields: dict = {}
        for part in msg.iter_parts():
            name = part.get_param("name", header="content-disposition")
            if not name:
                continue
            value = part.get_payload(decode=True) or b""
            if name in fields:
                fields[name] = (fields[name] if isinstance(fields[name], list) else [fields[name]]) + [value]
            else:
                fields[name] = value
        return fields
    raise RequestError(415, f"unsupported Content-Type {ctype!r}: send application/json or multipart/form-data")


def _json_field(fields: dict, name: str, default=None):
    """A field that is JSON in multipart (bytes) or already decoded in a JSON body."""
    if name not in fields:
        return default
    v = fields[name]
    if isinstance(v, (bytes, bytearray)):
        try:
            return json.loads(v.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise RequestError(400, f"field {name!r} must be JSON (e.g. [0.1, 0, 0] or 3)") from None
    return v


def _image_bytes(v, what: str) -> bytes:
    if isinstance(v, (bytes, bytearray)):
        return bytes(v)
    if isinstance(v, str):
        s = v.split(",", 1)[1] if v.startswith("data:") else v
        try:
            return base64.b64decode(s, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, f"{what} is not valid base64") from None
    raise RequestError(400, f"{what} must be a base64 string (JSON) or a file part (multipart)")


def decode_image(v, what: str, hw: tuple[int, int], preprocess: bool) -> np.ndarray:
    """Encoded image -> (H, W, 3) float32 RGB in [−1, 1]."""
    img = decode_bgr(_image_bytes(v, what))
    if img is None:
        raise RequestError(400, f"{what} cannot be decoded as an image (send JPEG or PNG)")
    if preprocess:
        return preprocess_bgr(img, hw)
    if img.shape[:2] != tuple(hw):
        raise RequestError(400, f"{what} is {img.shape[1]}x{img.shape[0]} (WxH); the model needs {hw[1]}x{hw[0]} "
                                "(resize it, or start the server with --preprocess)")
    return to_unit_range(np.ascontiguousarray(img[..., ::-1]))


def encode_jpeg(img, quality: int) -> str:
    """(H, W, 3) in [−1, 1] -> base64 JPEG."""
    return base64.b64encode(encode_image(to_uint8(img), ".jpg", quality)).decode("ascii")


def _vec3(v, name: str):
    if v is None:
        return None
    try:
        a = np.asarray(v, np.float32)
    except (TypeError, ValueError):
        raise RequestError(400, f"{name} must be a list of 3 numbers") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise RequestError(400, f"{name} must be a list of 3 finite numbers, got {v!r}")
    return a


def _int(v, name: str, default: int) -> int:
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v:
        raise RequestError(400, f"{name} must be an integer, got {v!r}")
    return int(v)


@dataclasses.dataclass(frozen=True)
class RequestParser:
    """Validation of /plan and /rollout fields (in the handler threads) into the arrays and
    options the service computes with; needs only the model's image size (H, W) and context
    length, so it is tested without compiling a model."""

    hw: tuple[int, int]
    ctx_n: int
    cfg: ServeConfig = ServeConfig()

    def context(self, fields: dict) -> np.ndarray:
        if "context" not in fields:
            raise RequestError(400, f"missing field 'context': {self.ctx_n} images, oldest first")
        ctx = fields["context"]
        ctx = ctx if isinstance(ctx, list) else [ctx]
        if len(ctx) != self.ctx_n:
            raise RequestError(400, f"'context' has {len(ctx)} images; the model needs exactly {self.ctx_n} (oldest first)")
        return np.stack([decode_image(v, f"context image {i}", self.hw, self.cfg.preprocess) for i, v in enumerate(ctx)])

    def plan(self, fields: dict) -> dict:
        if "goal" not in fields:
            raise RequestError(400, "missing field 'goal': the goal image")
        goal = fields["goal"]
        if isinstance(goal, list):
            raise RequestError(400, "'goal' must be one image")
        return {"context": self.context(fields), "goal": decode_image(goal, "goal image", self.hw, self.cfg.preprocess),
                "seed": _int(_json_field(fields, "seed"), "seed", self.cfg.seed),
                "mu": _vec3(_json_field(fields, "mu"), "mu"), "scale": _vec3(_json_field(fields, "scale"), "scale")}

    def rank(self, fields: dict, len_traj: int) -> dict:
        """-> context, goal, candidates (N, L, 3) zero-padded to L = len_traj, steps (N,), seed."""
        n_max = self.cfg.rank_candidates
        if n_max < 1:
            raise RequestError(404, "/rank is turned off on this server (rank_candidates = 0)")
        out = self.plan({k: v for k, v in fields.items() if k in ("context", "goal", "seed")})
        cands = _json_field(fields, "candidates")
        shape = f"1..{n_max} candidates, each a list of 1..{len_traj} finite [dx, dy, dyaw] normalised actions"
        if not isinstance(cands, list) or not 1 <= len(cands) <= n_max:
            raise RequestError(400, f"'candidates' must be {shape}")
        padded, steps = np.zeros((len(cands), len_traj, 3), np.float32), np.zeros(len(cands), np.int32)
        for i, c in enumerate(cands):
            try:
                a = np.asarray(c, np.float32)
            except (TypeError, ValueError):
                raise RequestError(400, f"candidate {i} is not a list of [dx, dy, dyaw] triples; send {shape}") from None
            if a.ndim != 2 or a.shape[1] != 3 or not 1 <= len(a) <= len_traj or not np.all(np.isfinite(a)):
                raise RequestError(400, f"candidate {i} has shape {a.shape}; send {shape}")
            padded[i, :len(a)], steps[i] = a, len(a)
        return {"context": out["context"], "goal": out["goal"], "seed": out["seed"], "candidates": padded, "steps": steps}

    def rollout(self, fields: dict) -> dict:
        acts = _json_field(fields, "actions")
        if acts is None:
            raise RequestError(400, "missing field 'actions': a list of [dx, dy, dyaw] normalised model actions")
        try:
            a = np.asarray(acts, np.float32)
        except (TypeError, ValueError):
            raise RequestError(400, "'actions' must be a list of [dx, dy, dyaw] triples") from None
        t = self.cfg.rollout_steps
        if a.ndim != 2 or a.shape[1] != 3 or not 1 <= len(a) <= t or not np.all(np.isfinite(a)):
            raise RequestError(400, f"'actions' must be 1..{t} finite [dx, dy, dyaw] triples, got shape {a.shape}")
        rel = _json_field(fields, "rel_t", 1.0 / REL_T_SCALE)
        try:
            r = np.broadcast_to(np.asarray(rel, np.float32), (len(a),))
        except (TypeError, ValueError):
            raise RequestError(400, f"'rel_t' must be a number or a list of {len(a)} numbers") from None
        if not np.all(np.isfinite(r)):
            raise RequestError(400, "'rel_t' must be finite")
        return {"context": self.context(fields), "actions": a, "rel_t": r,
                "seed": _int(_json_field(fields, "seed"), "seed", self.cfg.seed)}


# ============================================================================ the service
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


# ============================================================================ connections
def is_loopback(host: str) -> bool:
    """Whether `host` (an address or a name) reaches this machine only: it is, or every address it
    resolves to is, a loopback address. "" and 0.0.0.0 (every interface) are not."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if not host:
        return False
    try:
        addrs = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except (socket.gaierror, UnicodeError):
        return False  # the bind reports the name
    return bool(addrs) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)


def check_host(cfg: ServeConfig) -> bool:
    """Refuse (MWMError) a host other machines can reach when no token is set, unless
    `cfg.insecure`; -> whether the service is so exposed (insecure), for the caller to warn."""
    if cfg.token is not None or is_loopback(cfg.host):
        return False
    if not cfg.insecure:
        raise MWMError(f"refusing to serve on {cfg.host!r} without a token: anyone who can reach it could call /plan, "
                       "/rank and /rollout. Pass --token TOKEN (or set MWM_SERVE_TOKEN) and put TLS in front of it "
                       "(docs/library.md), bind 127.0.0.1, or pass --insecure to serve it open anyway")
    return True


class _DeadlineReader(io.RawIOBase):
    """A connection's socket reads under one deadline (time.monotonic()), set anew per request by
    `arm`: each recv waits at most until it, so a client that trickles bytes cannot stretch a
    request past it, as a per-recv socket timeout would let it."""

    def __init__(self, sock: socket.socket):
        self.sock, self.deadline, self.then_s, self.why = sock, 0.0, None, ""

    def readable(self) -> bool:
        return True

    def arm(self, within_s: float, why: str, then_s: float | None = None):
        """Reads until the next `arm` must end within `within_s` from now; with `then_s`, the wait
        for the request's first byte has `within_s` and the rest of it `then_s` from that byte."""
        self.deadline, self.then_s, self.why = time.monotonic() + within_s, then_s, why

    def readinto(self, b) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(self.why)
        self.sock.settimeout(left)
        try:
            n = self.sock.recv_into(b)
        except TimeoutError:
            raise TimeoutError(self.why) from None
        if n and self.then_s is not None:
            self.arm(self.then_s, "the request did not arrive within the read timeout")
        return n


_BUSY_BODY = b'{"error": "the server has reached its maximum of open connections; retry later", "status": 503}'
_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nContent-Length: %d\r\n"
         b"Retry-After: 1\r\nConnection: close\r\n\r\n%s" % (len(_BUSY_BODY), _BUSY_BODY))


class _HTTPServer(ThreadingHTTPServer):
    """ThreadingHTTPServer holding at most `max_connections` open connections (one thread each):
    one more is answered 503 by the accepting thread, without waiting, and closed."""

    daemon_threads = True
    block_on_close = False  # shutting down does not wait for stalled clients' threads
    request_queue_size = 128  # the listen backlog: a burst of connects waits for accept() rather than being dropped

    def __init__(self, address, handler, max_connections: int):
        self.max_connections, self.open_connections, self._count = max_connections, 0, threading.Lock()
        super().__init__(address, handler)

    def process_request(self, request, client_address):
        with self._count:
            full = self.open_connections >= self.max_connections
            self.open_connections += not full
        if full:
            _refuse(request)
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)  # starts the connection's thread
        except BaseException:
            self._release()  # no thread started to release it
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)  # handles, then closes the socket
        finally:
            self._release()

    def _release(self):
        with self._count:
            self.open_connections -= 1

    def handle_error(self, request, client_address):
        if isinstance(sys.exc_info()[1], OSError):  # a client gone away (reset, broken pipe) is no server fault
            log.debug("connection from %s ended", client_address, exc_info=True)
        else:
            log.exception("connection from %s failed", client_address)


def _refuse(sock: socket.socket):
    """The 503 to a connection over the maximum, sent without blocking the accepting thread (it fits
    a fresh socket's send buffer); what the client sent so far is read first, because closing a
    socket with unread bytes resets the connection and the client could lose the answer."""
    try:
        sock.setblocking(False)
        sock.send(_BUSY)
        for _ in range(4):
            if not sock.recv(1 << 16):
                break
    except OSError:  # BlockingIOError once nothing more has arrived; or the client is gone
        pass


class _Job:
    __slots__ = ("kind", "arg", "done", "result", "error", "t_queued", "t_start")

    def __init__(self, kind: str, arg):
        self.kind, self.arg, self.done = kind, arg, threading.Event()
        self.result = self.error = None
        self.t_queued, self.t_start = time.perf_counter(), None


_STOP = object()  # the worker's shutdown sentinel
BATCHED = ("plan", "rank")  # kinds gathered into one call; /rollout runs one request at a time


class Server:
    """The HTTP front end: a ThreadingHTTPServer and one worker thread running the jobs in order,
    gathering /plan and /rank requests into batches (see the module doc).

    `start()` serves in a background thread (tests, embedding); `serve_forever()` in this one.
    `port` is the bound port (useful with port 0)."""

    def __init__(self, service: PlanService, cfg: ServeConfig | None = None):
        self.service, self.cfg = service, cfg or service.cfg
        self.jobs: queue.Queue = queue.Queue(maxsize=self.cfg.queue_size)
        self._worker = threading.Thread(target=self._work, name="mwm-serve-worker", daemon=True)
        if check_host(self.cfg):
            log.warning("serving on %s without a token (insecure): anyone who can reach it can call /plan, /rank and "
                        "/rollout", self.cfg.host)
        self._http = _HTTPServer((self.cfg.host, self.cfg.port), _make_handler(self), self.cfg.max_connections)
        self._thread: threading.Thread | None = None
        self._worker.start()

    @property
    def port(self) -> int:
        return self._http.server_address[1]

    @property
    def open_connections(self) -> int:
        """Connections now open (each holds a handler thread until it closes)."""
        return self._http.open_connections

    @property
    def url(self) -> str:
        return f"http://{self.cfg.host}:{self.port}"

    def _gather(self, first: _Job) -> tuple[list[_Job], object]:
        """first and the jobs of its kind that arrive within the window (up to the max batch);
        -> (batch, the next job of another kind or _STOP, else None)."""
        batch = [first]
        if first.kind not in BATCHED:
            return batch, None
        deadline = time.perf_counter() + self.cfg.batch_window_ms / 1000
        while len(batch) < self.service.cfg.max_batch:  # the largest compiled size
            left = deadline - time.perf_counter()
            try:
                job = self.jobs.get(timeout=left) if left > 0 else self.jobs.get_nowait()
            except queue.Empty:
                break
            if job is _STOP or job.kind != first.kind:
                return batch, job
            batch.append(job)
        return batch, None

    def _work(self):
        held = None
        while True:
            first, held = (held if held is not None else self.jobs.get()), None
            if first is _STOP:
                return
            batch, held = self._gather(first)
            t = time.perf_counter()
            for job in batch:
                job.t_start = t
            try:
                results = getattr(self.service, f"{first.kind}_batch")([job.arg for job in batch])
                for job, res in zip(batch, results):
                    job.result = res
                self.service.served += len(batch)
            except Exception as e:  # reported to every client of the batch; the worker keeps going
                log.exception("request failed")
                for job in batch:
                    job.error = e
            finally:
                for job in batch:
                    job.done.set()

    def submit(self, kind: str, arg) -> dict:
        """Queue one parsed request of `kind` ("plan", "rank", "rollout") and wait for its answer."""
        job = _Job(kind, arg)
        try:
            self.jobs.put_nowait(job)
        except queue.Full:
            raise RequestError(503, f"the server is busy ({self.cfg.queue_size} requests queued); retry later") from None
        if not job.done.wait(self.cfg.request_timeout_s):
            raise RequestError(504, f"the request did not finish within {self.cfg.request_timeout_s} s")
        if job.error is not None:
            if isinstance(job.error, (RequestError, MWMError)):
                raise RequestError(400, str(job.error))
            raise job.error
        out = job.result
        t = out.setdefault("timing_ms", {})
        t["queue"] = 1000 * (job.t_start - job.t_queued)
        t["total"] = 1000 * (time.perf_counter() - job.t_queued)
        return out

    def start(self) -> Server:
        self._thread = threading.Thread(target=self._http.serve_forever, name="mwm-serve-http", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self):
        self._http.serve_forever()

    def shutdown(self):
        """Stop accepting requests, finish the worker, close the socket."""
        if self._thread is not None:
            self._http.shutdown()
            self._thread.join(timeout=10)
        self._http.server_close()
        self.jobs.put(_STOP)
        self._worker.join(timeout=10)


def _make_handler(server: Server):
    svc, cfg = server.service, server.cfg

    class Handler(BaseHTTPRequestHandler):
        server_version = "mwmjax"
        protocol_version = "HTTP/1.1"

        def setup(self):
            super().setup()
            self.rfile.close()  # reads go through the deadline instead
            self._reader = _DeadlineReader(self.connection)
            self.rfile = io.BufferedReader(self._reader)
            self._reader.arm(cfg.read_timeout_s, "the first request did not arrive within the read timeout")

        def handle(self):
            self.close_connection = True
            self.handle_one_request()
            while not self.close_connection:  # keep-alive: the next request on this connection
                self._reader.arm(cfg.idle_timeout_s, "idle for longer than the idle timeout", cfg.read_timeout_s)
                self.handle_one_request()

        def log_message(self, fmt, *args):
            log.info("%s %s", self.address_string(), fmt % args)

        def send_response(self, code, message=None):
            self.connection.settimeout(cfg.read_timeout_s)  # a client must take its answer within it too
            super().send_response(code, message)

        def _send(self, status: int, obj: dict, headers: dict | None = None):
            data = json.dumps(jsonable(obj), allow_nan=False).encode()  # strict JSON: non-finite numbers are null
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(data)

        def _error(self, status: int, message: str, headers: dict | None = None):
            self._send(status, {"error": message, "status": status}, headers)

        def _authorised(self) -> bool:
            """Whether the request carries the token (or none is needed); else answers 401."""
            if cfg.token is None:
                return True
            scheme, _, given = self.headers.get("Authorization", "").strip().partition(" ")
            if scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), cfg.token.encode()):
                return True
            self._discard_body()
            challenge = 'Bearer realm="mwm serve"' + (', error="invalid_token"' if given else "")
            self._error(401, "send the service token: 'Authorization: Bearer <token>'", {"WWW-Authenticate": challenge})
            return False

        def _discard_body(self):
            """Read and drop an unread body (up to 8 × the limit, so the client sees the answer rather
            than a reset; within the read timeout) and close the connection after the answer."""
            self.close_connection = True
            try:
                left = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                return
            if left > 8 * cfg.max_body_bytes:
                return
            try:
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 16))
                    if not chunk:
                        break
                    left -= len(chunk)
            except TimeoutError:
                pass

        def _body(self) -> bytes:
            self._body_read = True
            raw = self.headers.get("Content-Length")
            if raw is None:
                self.close_connection = True
                raise RequestError(411, "send a Content-Length header")
            try:
                n = int(raw)
                if n < 0:
                    raise ValueError
            except ValueError:
                self.close_connection = True
                raise RequestError(400, f"bad Content-Length {raw!r}") from None
            limit = cfg.max_body_bytes
            if n > limit:
                self._discard_body()
                raise RequestError(413, f"body of {n} bytes exceeds the {limit}-byte limit")
            try:
                body = self.rfile.read(n)
            except TimeoutError:
                self.close_connection = True
                raise RequestError(408, f"the request did not arrive within the {cfg.read_timeout_s:g} s read timeout") from None
            if len(body) != n:
                self.close_connection = True
                raise RequestError(400, f"body ended after {len(body)} of {n} bytes")
            return body

        def do_GET(self):
            try:
                if self.path.split("?")[0] != "/health":
                    if not self._authorised():
                        return
                    raise RequestError(404, f"no such endpoint {self.path!r}: GET /health, POST /plan, /rank, /rollout")
                self._send(200, {"status": "ok", "queue_depth": server.jobs.qsize(),
                                 "connections": {"open": server.open_connections, "max": cfg.max_connections},
                                 "token_required": cfg.token is not None, **svc.health()})
            except RequestError as e:
                self._error(e.status, str(e))
            except Exception as e:  # never let one request take the server down
                log.exception("GET failed")
                self._error(500, f"internal error: {type(e).__name__}: {e}")

        def do_POST(self):
            self._body_read = False
            try:
                if not self._authorised():
                    return
                path = self.path.split("?")[0]
                kind = path[1:]
                if kind not in ("plan", "rank", "rollout"):
                    raise RequestError(404, f"no such endpoint {path!r}: POST /plan, /rank or /rollout")
                fields = parse_body(self.headers.get("Content-Type", ""), self._body())
                out = server.submit(kind, getattr(svc, f"parse_{kind}")(fields))
                self._send(200, out)
            except RequestError as e:
                if not self._body_read:  # left unread, it would be taken for the next request
                    self._discard_body()
                self._error(e.status, str(e))
            except Exception as e:
                log.exception("POST failed")
                self._error(500, f"internal error: {type(e).__name__}: {e}")

        def _not_allowed(self):
            if not self._authorised():
                return
            self._discard_body()
            self._error(405, f"method {self.command} not allowed: GET /health, POST /plan, /rank, /rollout")

        do_PUT = do_DELETE = do_PATCH = _not_allowed

    return Handler
