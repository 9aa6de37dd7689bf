"""mwmjax.serve driven by a real HTTP client (urllib) on 127.0.0.1: /health, /plan (JSON and
multipart), /rollout, every kind of bad request, a busy worker not blocking /health, a full
queue, and the server still serving afterwards."""

from __future__ import annotations

import base64
import json
import threading
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from mwmjax import plan as P
from mwmjax.model import SamplerConfig
from mwmjax.serve import PlanService, ServeConfig, Server

from models import tiny_model

CEM = P.CEMConfig(num_samples=6, topk=2, iterations=2, repeats=1, len_traj=3, sampler=SamplerConfig("ddim", 2))



def jpeg(seed: int, size=(32, 32)) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, size + (3,), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


@pytest.fixture(scope="module")
def server():
    svc = PlanService(tiny_model(), CEM, P.PixelScorer(), ServeConfig(port=0, max_body_bytes=200_000, rollout_steps=3, queue_size=1))
    srv = Server(svc).start()
    yield srv
    srv.shutdown()


def call(srv, path, body=None, *, ctype="application/json", method=None, headers=None, timeout=60):
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    req = urllib.request.Request(srv.url + path, data=data, method=method or ("POST" if data is not None else "GET"))
    if data is not None and ctype:
        req.add_header("Content-Type", ctype)
    for k, v in (headers or {}).items():
        req.add_header(k, v)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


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
    real = svc.plan

    def gated(req):
        entered.set()
        assert release.wait(30)
        return real(req)

    svc.plan = gated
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
        svc.plan = real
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
