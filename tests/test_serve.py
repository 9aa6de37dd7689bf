"""mwmjax.serve driven by a real HTTP client (urllib) on 127.0.0.1, every answer parsed as strict
JSON: /health, /plan (JSON and multipart), /rollout, every kind of bad request, a busy worker not
blocking /health, a full queue, and the server still serving afterwards; served plans and
rollouts equal the direct `cem_plan` / `rollout` on the same decoded images (context oldest
first), rel_t and preprocess. Stalled clients, limits and the token: test_serve_clients.py."""

from __future__ import annotations

import base64
import dataclasses
import json
import threading
import urllib.error
import urllib.request

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax.planning.cem import cem_plan
from mwmjax.planning.rank import RankConfig, rank
from mwmjax.planning.rollout import decode_frames, rollout_jit
from mwmjax.planning.scorers import PixelScorer
from mwmjax.serve.config import ServeConfig
from mwmjax.serve.parsing import encode_jpeg
from mwmjax.serve.server import Server
from mwmjax.serve.service import PlanService

from models import SERVE_CEM

CEM = SERVE_CEM  # the planner of the `plan_service` fixture (conftest.py)



def jpeg(seed: int, size=(32, 32)) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, size + (3,), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


@pytest.fixture(scope="module")
def server(plan_service):
    srv = Server(plan_service).start()
    yield srv
    srv.shutdown()


def _no_constant(name):
    raise AssertionError(f"the service wrote {name}, which is not JSON")


def strict_json(data: bytes):
    """RFC 8259 JSON only: NaN, Infinity and -Infinity (which json.loads takes by default) fail."""
    return json.loads(data, parse_constant=_no_constant)


def call(srv, path, body=None, *, ctype="application/json", method=None, headers=None, timeout=60):
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    req = urllib.request.Request(srv.url + path, data=data, method=method or ("POST" if data is not None else "GET"))
    if data is not None and ctype:
        req.add_header("Content-Type", ctype)
    for k, v in (headers or {}).items():
        req.add_header(k, v)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, strict_json(r.read())
    except urllib.error.HTTPError as e:
        return e.code, strict_json(e.read())


def plan_body(**kw):
    body = {"context": [b64(jpeg(i)) for i in range(4)], "goal": b64(jpeg(9)), "seed": 3}
    body.update(kw)
    return body


def multipart(fields: list[tuple[str, bytes, bool]]) -> tuple[bytes, str]:
    boundary = "mwmtestboundary42"
    out = b""
    for name, value, is_file in fields:
        disp = f'form-data; name="{name}"' + (f'; filename="{name}.jpg"' if is_file else "")
        ctype = "image/jpeg" if is_file else "text/plain"
        out += f"--{boundary}\r\nContent-Disposition: {disp}\r\nContent-Type: {ctype}\r\n\r\n".encode() + value + b"\r\n"
    return out + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def test_health(server):
    code, h = call(server, "/health")
    assert code == 200 and h["status"] == "ok"
    assert h["image_size"] == [32, 32] and h["context_size"] == 4 and h["rollout_steps"] == 3
    assert h["planner"]["num_samples"] == 6 and h["compile_s"] > 0


def test_plan_json_and_multipart_agree(server):
    code, r = call(server, "/plan", plan_body())
    assert code == 200, r
    assert np.asarray(r["deltas"]).shape == (3, 3) and np.asarray(r["waypoints"]).shape == (3, 2)
    assert np.asarray(r["poses"]).shape == (3, 3) and np.isfinite(r["score"])
    # Poses are the waypoints in metres (sim spacing 0.25 m).
    np.testing.assert_allclose(np.asarray(r["poses"])[:, :2], np.asarray(r["waypoints"]) * 0.25, rtol=1e-5, atol=1e-6)
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(r["terminal_frame"]), np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (32, 32, 3)
    assert {"queue", "plan", "total"} <= set(r["timing_ms"])
    # Same request, same seed, same plan; the multipart form gives the same answer.
    body, ctype = multipart([("context", jpeg(i), True) for i in range(4)] + [("goal", jpeg(9), True), ("seed", b"3", False)])
    code, m = call(server, "/plan", body, ctype=ctype)
    assert code == 200, m
    np.testing.assert_allclose(m["deltas"], r["deltas"], rtol=1e-6)
    # Options change the plan: another seed and another initial mean.
    code, o = call(server, "/plan", plan_body(seed=4, mu=[-0.3, 0.2, 0.0]))
    assert code == 200 and not np.allclose(o["deltas"], r["deltas"])


def test_rollout(server):
    code, r = call(server, "/rollout", {"context": [b64(jpeg(i)) for i in range(4)], "actions": [[0.1, 0, 0], [0.2, 0.1, 0.1]]})
    assert code == 200, r
    assert len(r["frames"]) == 2
    body, ctype = multipart([("context", jpeg(i), True) for i in range(4)] + [("actions", b"[[0.1, 0, 0]]", False)])
    code, m = call(server, "/rollout", body, ctype=ctype)
    assert code == 200 and len(m["frames"]) == 1
    assert m["frames"][0] == r["frames"][0]  # same seed, same first action: same first frame


@pytest.mark.parametrize("kind", ["missing_goal", "missing_context", "few_context", "bad_b64", "not_image", "wrong_size",
                                  "bad_json", "not_object", "bad_mu", "bad_seed", "oversized", "bad_ctype",
                                  "too_many_actions", "no_actions", "bad_multipart_json"])
def test_bad_requests_get_4xx_and_the_server_survives(server, kind):
    ctx = [b64(jpeg(i)) for i in range(4)]
    path, body, ctype, want = "/plan", None, "application/json", 400
    if kind == "missing_goal":
        body = {"context": ctx}
    elif kind == "missing_context":
        body = {"goal": ctx[0]}
    elif kind == "few_context":
        body = plan_body(context=ctx[:3])
    elif kind == "bad_b64":
        body = plan_body(goal="not base64 !!")
    elif kind == "not_image":
        body = plan_body(goal=b64(b"\xff\xd8 this is no jpeg \xff\xd9"))
    elif kind == "wrong_size":
        body = plan_body(goal=b64(jpeg(1, (24, 40))))
    elif kind == "bad_json":
        body = b"{not json"
    elif kind == "not_object":
        body = b"[1, 2]"
    elif kind == "bad_mu":
        body = plan_body(mu=[0.1, "x"])
    elif kind == "bad_seed":
        body = plan_body(seed=1.5)
    elif kind == "oversized":
        body, want = b"x" * 250_000, 413
    elif kind == "bad_ctype":
        body, ctype, want = b"hello", "text/plain", 415
    elif kind == "too_many_actions":
        path, body = "/rollout", {"context": ctx, "actions": [[0, 0, 0]] * 4}
    elif kind == "no_actions":
        path, body = "/rollout", {"context": ctx}
    elif kind == "bad_multipart_json":
        path = "/rollout"
        body, ctype = multipart([("context", jpeg(i), True) for i in range(4)] + [("actions", b"[[0, 0", False)])
    code, r = call(server, path, body, ctype=ctype)
    assert code == want, r
    assert isinstance(r["error"], str) and r["error"]
    assert call(server, "/health")[0] == 200


def test_wrong_paths_and_methods(server):
    assert call(server, "/nope")[0] == 404
    assert call(server, "/plans", {"a": 1})[0] == 404
    code, r = call(server, "/plan", b"{}", method="PUT")
    assert code == 405 and "not allowed" in r["error"]


def test_busy_worker_does_not_block_health_and_a_full_queue_answers_503(server):
    svc = server.service
    entered, release = threading.Event(), threading.Event()
    real = svc.plan_batch

    def gated(reqs):
        entered.set()
        assert release.wait(30)
        return real(reqs)

    svc.plan_batch = gated
    results = []
    try:
        first = threading.Thread(target=lambda: results.append(call(server, "/plan", plan_body())))
        first.start()
        assert entered.wait(30)  # the worker is now busy with the first request
        code, h = call(server, "/health", timeout=5)
        assert code == 200 and h["queue_depth"] == 0
        second = threading.Thread(target=lambda: results.append(call(server, "/plan", plan_body())))
        second.start()
        for _ in range(100):  # wait until the second request sits in the queue (size 1)
            if server.jobs.qsize() == 1:
                break
            threading.Event().wait(0.05)
        assert server.jobs.qsize() == 1
        code, r = call(server, "/plan", plan_body(), timeout=10)
        assert code == 503 and "busy" in r["error"]
        assert call(server, "/health", timeout=5)[1]["queue_depth"] == 1
    finally:
        release.set()
        svc.plan_batch = real
    first.join(60)
    second.join(60)
    assert sorted(c for c, _ in results) == [200, 200]
    assert call(server, "/plan", plan_body())[0] == 200


def test_service_errors_do_not_kill_the_worker(server):
    svc = server.service
    real = svc.rollout
    svc.rollout = lambda req: 1 / 0
    try:
        code, r = call(server, "/rollout", {"context": [b64(jpeg(i)) for i in range(4)], "actions": [[0, 0, 0]]})
        assert code == 500 and "ZeroDivisionError" in r["error"]
    finally:
        svc.rollout = real
    code, r = call(server, "/rollout", {"context": [b64(jpeg(i)) for i in range(4)], "actions": [[0, 0, 0]]})
    assert code == 200 and len(r["frames"]) == 1


# ============================================================================ served = direct
def rgb_unit(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) RGB float32 in [−1, 1] (torchvision's (x/255 − 0.5)/0.5), by hand."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return ((bgr[..., ::-1].astype(np.float32) / np.float32(255)) - np.float32(0.5)) / np.float32(0.5)


def direct_plan(wm, context: list[bytes], goal: bytes, seed: int, cfg=CEM, **kw):
    ctx = wm.encode(jnp.asarray(np.stack([rgb_unit(c) for c in context])[None]))
    return cem_plan(wm, ctx, jnp.asarray(rgb_unit(goal)[None]), jax.random.PRNGKey(seed), cfg, PixelScorer(), **kw)


def assert_same_plan(served: dict, r):
    np.testing.assert_allclose(served["deltas"], np.asarray(r.deltas[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(served["waypoints"], np.asarray(r.positions[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(served["mu"], np.asarray(r.mu[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(served["score"], float(r.score[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(served["best_score"], float(r.best_score[0]), rtol=1e-5, atol=1e-6)


def ramp_frames(n: int = 4) -> list[bytes]:
    """Context frames a model tells apart: each its own brightness and stripe phase."""
    out = []
    for i in range(n):
        img = np.full((32, 32, 3), 40 + 50 * i, np.uint8)
        img[:, (4 * i) % 32 : (4 * i) % 32 + 6] = 250 - 40 * i
        out.append(cv2.imencode(".png", img)[1].tobytes())  # lossless: the decode is exact
    return out


def test_served_plan_equals_cem_plan_on_the_same_images(server):
    """/plan is cem_plan on the decoded context (oldest first) and goal, with the request's seed,
    mu and the service's settings; the same frames in the reverse order plan differently, so a
    service that reversed (or shuffled) the context could not pass."""
    wm = server.service.wm
    frames, goal = ramp_frames(), jpeg(9)
    code, r = call(server, "/plan", {"context": [b64(f) for f in frames], "goal": b64(goal), "seed": 5,
                                     "mu": [-0.2, 0.1, 0.0]})
    assert code == 200, r
    want = direct_plan(wm, frames, goal, 5, mu=jnp.array([-0.2, 0.1, 0.0]))
    assert_same_plan(r, want)
    # The reversed context changes the plan's score by ~4e-4, over 30x the 1e-5 the comparison allows.
    rev = direct_plan(wm, frames[::-1], goal, 5, mu=jnp.array([-0.2, 0.1, 0.0]))
    assert abs(float(rev.score[0]) - r["score"]) > 10 * (1e-6 + 1e-5 * abs(r["score"]))
    # the default seed and mu are the service's (ServeConfig.seed, the dataset's cem_mu)
    code, d = call(server, "/plan", {"context": [b64(f) for f in frames], "goal": b64(goal)})
    assert code == 200
    assert_same_plan(d, direct_plan(wm, frames, goal, ServeConfig().seed))


_encode = jax.jit(lambda w, x: w.encode(x))
_decode = jax.jit(lambda w, z: decode_frames(w, z))


def direct_rollout(wm, frames: list[bytes], actions, rel_t, seed: int, steps: int = 3) -> list[str]:
    """The rollout the service promises, as JPEGs: T = `steps` padded actions, rel_t padded with its
    last value, the frames of the given actions."""
    n = len(actions)
    acts = np.zeros((1, steps, 3), np.float32)
    acts[0, :n] = actions
    rel = np.full((1, steps), np.asarray(rel_t, np.float32).reshape(-1)[-1], np.float32)
    rel[0, :n] = rel_t
    ctx = _encode(wm, jnp.asarray(np.stack([rgb_unit(f) for f in frames])[None]))
    z = rollout_jit(wm, ctx, jnp.asarray(acts), jnp.asarray(rel), jax.random.PRNGKey(seed), sampler=CEM.sampler,
                    context=CEM.context, return_all=True)
    return [encode_jpeg(f, 90) for f in np.asarray(_decode(wm, z))[0, :n]]


def _pixels(frames: list[str]) -> np.ndarray:
    return np.stack([cv2.imdecode(np.frombuffer(base64.b64decode(f), np.uint8), cv2.IMREAD_COLOR) for f in frames]).astype(int)


@pytest.mark.parametrize("rel_t", [None, 0.25, [0.25, 0.5]])
def test_served_rollout_equals_the_rollout_with_its_rel_t(server, rel_t):
    """/rollout with the default rel_t (1/128), a scalar, or one per action equals the direct
    rollout with those values; the context order and rel_t both change the frames."""
    wm = server.service.wm
    frames, acts = ramp_frames(), [[0.3, 0.1, 0.0], [0.2, -0.1, 0.2]]
    body = {"context": [b64(f) for f in frames], "actions": acts, "seed": 2}
    if rel_t is not None:
        body["rel_t"] = rel_t
    code, r = call(server, "/rollout", body)
    assert code == 200, r
    rel = 1 / 128 if rel_t is None else rel_t
    want = direct_rollout(wm, frames, acts, np.broadcast_to(np.asarray(rel, np.float32), (2,)), 2)
    assert r["frames"] == want  # the same computation: the same JPEG bytes
    # ... and the test can tell: another rel_t or the reversed context changes pixels by 19-41 levels
    other = direct_rollout(wm, frames, acts, np.full((2,), 0.75, np.float32), 2)
    reversed_ctx = direct_rollout(wm, frames[::-1], acts, np.broadcast_to(np.asarray(rel, np.float32), (2,)), 2)
    for alt in (other, reversed_ctx):
        assert np.abs(_pixels(r["frames"]) - _pixels(alt)).max() >= 10


def test_bad_rel_t_is_refused(server):
    ctx = [b64(f) for f in ramp_frames()]
    for bad in ([0.1, 0.2, 0.3], "soon", [float("inf")]):
        code, r = call(server, "/rollout", {"context": ctx, "actions": [[0, 0, 0], [0, 0, 0]], "rel_t": bad})
        assert code == 400 and "rel_t" in r["error"], (bad, r)


def nwm_preprocess(data: bytes) -> np.ndarray:
    """NWM's transform written out for a 40×80 (H×W) frame: the centred 4:3 box (40×53 at column
    round(27/2) = 14), INTER_AREA down to 32×32, RGB, [−1, 1]."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (40, 80, 3)
    small = cv2.resize(np.ascontiguousarray(bgr[:, 14:67]), (32, 32), interpolation=cv2.INTER_AREA)
    return ((small[..., ::-1].astype(np.float32) / np.float32(255)) - np.float32(0.5)) / np.float32(0.5)


def test_preprocess_server_crops_and_resizes_like_nwm(server):
    """With preprocess=True any size is accepted and centre-cropped to 4:3, then resized: the plan
    equals cem_plan on the frames so transformed (not merely resized: the crop is tested)."""
    wm = server.service.wm
    svc = PlanService(wm, CEM, PixelScorer(), ServeConfig(port=0, preprocess=True, rollout_steps=3, batch_sizes=(1,),
                                                          rank_candidates=0))
    srv = Server(svc).start()
    try:
        rng = np.random.default_rng(3)
        frames = [cv2.imencode(".png", rng.integers(0, 255, (40, 80, 3), dtype=np.uint8))[1].tobytes() for _ in range(5)]
        code, r = call(srv, "/plan", {"context": [b64(f) for f in frames[:4]], "goal": b64(frames[4]), "seed": 1})
        assert code == 200, r
        ctx = wm.encode(jnp.asarray(np.stack([nwm_preprocess(f) for f in frames[:4]])[None]))
        want = cem_plan(wm, ctx, jnp.asarray(nwm_preprocess(frames[4])[None]), jax.random.PRNGKey(1), CEM, PixelScorer())
        assert_same_plan(r, want)
        assert call(srv, "/health")[1]["preprocess"] is True
    finally:
        srv.shutdown()
    code, r = call(server, "/plan", {"context": [b64(f) for f in frames[:4]], "goal": b64(frames[4])})
    assert code == 400 and "--preprocess" in r["error"]  # the default server wants the exact size


# ============================================================================ batching and /rank
def test_batched_plans_equal_the_plans_made_one_at_a_time(server):
    """Three robots asking within the window get one planner call (padded to the compiled 4) and
    each the plan it gets alone with its seed, goal and mu; their timings are their own."""
    svc = server.service
    wide = Server(svc, dataclasses.replace(svc.cfg, batch_window_ms=3000.0, queue_size=8)).start()
    bodies = [plan_body(seed=s, goal=b64(jpeg(20 + s)), **({"mu": [-0.2, 0.1, 0.0]} if s == 2 else {})) for s in (1, 2, 3)]
    results: dict = {}
    try:
        threads = [threading.Thread(target=lambda i=i, b=b: results.__setitem__(i, call(wide, "/plan", b)))
                   for i, b in enumerate(bodies)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        wide.shutdown()
    for i, b in enumerate(bodies):
        code, r = results[i]
        assert code == 200, r
        assert r["batch"] == {"requests": 3, "padded_to": 4}
        alone = svc.plan(svc.parse_plan(b))
        assert alone["batch"] == {"requests": 1, "padded_to": 1}
        for k in ("deltas", "waypoints", "mu", "std", "poses"):
            np.testing.assert_allclose(r[k], alone[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(r["score"], alone["score"], rtol=1e-5, atol=1e-6)
        assert {"queue", "plan", "total"} <= set(r["timing_ms"])
    ctx = [c for c in bodies[0]["context"]]
    want = direct_plan(server.service.wm, [base64.b64decode(c) for c in ctx], jpeg(21), 1)
    assert_same_plan(results[0][1], want)
    assert not np.allclose(results[0][1]["deltas"], results[2][1]["deltas"])  # each robot its own plan


def test_served_rank_equals_a_direct_rank_call(server):
    """/rank with candidates of 3 and 2 steps equals planning.rank.rank on the decoded images with the
    request's seed (the shorter padded, n_steps its length); the best is the argmax."""
    wm = server.service.wm
    frames, goal = ramp_frames(), jpeg(9)
    cands = [[[0.3, 0.1, 0.0], [0.2, -0.1, 0.2], [0.1, 0.0, 0.0]], [[-0.2, 0.3, 0.1], [0.0, 0.2, 0.0]],
             [[0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.0, 0.1]]]
    code, r = call(server, "/rank", {"context": [b64(f) for f in frames], "goal": b64(goal), "candidates": cands, "seed": 6})
    assert code == 200, r
    padded = np.zeros((1, 3, 3, 3), np.float32)
    for i, c in enumerate(cands):
        padded[0, i, :len(c)] = c
    ctx = wm.encode(jnp.asarray(np.stack([rgb_unit(c) for c in frames])[None]))
    want = rank(wm, ctx, jnp.asarray(rgb_unit(goal)[None]), padded, jax.random.PRNGKey(6), RankConfig.from_cem(CEM),
                PixelScorer(), n_steps=jnp.array([[3, 2, 3]]))
    np.testing.assert_allclose(r["scores"], np.asarray(want.scores[0]), rtol=1e-5, atol=1e-6)
    assert r["best"] == int(want.best[0]) and np.ptp(r["scores"]) > 0
    np.testing.assert_allclose(r["best_waypoints"], np.asarray(want.positions[0, r["best"], :len(cands[r["best"]])]),
                               rtol=1e-5, atol=1e-6)
    code, bad = call(server, "/rank", {"context": [b64(f) for f in frames], "goal": b64(goal), "candidates": cands * 2})
    assert code == 400 and "candidates" in bad["error"]
