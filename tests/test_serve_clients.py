"""mwmjax.serve against hostile and broken clients, on 127.0.0.1 with raw sockets and short
timeouts: stalled and trickling requests closed at the read deadline while /plan is answered,
keep-alive connections closed when idle, connections over the maximum answered 503 at once, the
bearer token, the refusal to serve a reachable host without one, strict JSON, and models with
non-finite parameters (refused by the service, warned about by load_model)."""

from __future__ import annotations

import dataclasses
import json
import logging
import socket
import time
import urllib.error
import urllib.request
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_serve import call, plan_body, strict_json

from mwmjax.cli import main
from mwmjax.errors import MWMError
from mwmjax.model import load_model, nonfinite_count, save_model
from mwmjax.planning.scorers import PixelScorer
from mwmjax.serve.config import ServeConfig
from mwmjax.serve.server import Server, check_host, is_loopback
from mwmjax.serve.service import PlanService

from models import SERVE_CEM, tiny_model

HALF_HEADERS = b"POST /plan HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty"
HALF_BODY = b"POST /plan HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n" + b"{" * 500
HEALTH = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"


def serving(svc, **cfg) -> Server:
    return Server(svc, dataclasses.replace(svc.cfg, **cfg)).start()


def connect(srv) -> socket.socket:
    return socket.create_connection(("127.0.0.1", srv.port), timeout=10)


def until_closed(sock: socket.socket, deadline: float) -> tuple[float, bytes]:
    """Read until the server closes the connection -> (time.monotonic() then, the bytes it sent)."""
    got = b""
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"the server kept the connection open (it sent {got[:60]!r})"
        sock.settimeout(left)
        try:
            chunk = sock.recv(1 << 16)
        except ConnectionResetError:
            chunk = b""
        except TimeoutError:
            continue
        if not chunk:
            return time.monotonic(), got
        got += chunk


def parse_response(data: bytes) -> tuple[int, dict, bytes]:
    """An HTTP response's bytes -> (status, headers (lower-case names), body)."""
    head, body = data.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
    assert len(body) == int(headers["content-length"]), (headers, body)
    return int(lines[0].split()[1]), headers, body


def read_response(sock: socket.socket) -> tuple[int, dict, bytes]:
    """One HTTP response from a raw socket (which stays open)."""
    data = b""
    while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < int(
            data.lower().split(b"content-length:", 1)[1].split(b"\r\n", 1)[0]):
        chunk = sock.recv(1 << 16)
        assert chunk, f"connection closed mid-response: {data!r}"
        data += chunk
    return parse_response(data)


def wait_for(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


# ============================================================================ slow and stalled clients
def test_64_stalled_connections_are_closed_at_the_read_timeout_while_plan_is_answered(plan_service):
    """64 clients that send half the headers or half the body and stop hold their connections
    until the read timeout (not earlier), then are closed (the half bodies with a 408); /health
    and /plan are answered meanwhile, with all 64 open."""
    timeout = 3.0
    srv = serving(plan_service, read_timeout_s=timeout, max_connections=80)
    stalled = []
    try:
        for i in range(64):
            s = connect(srv)
            opened = time.monotonic()
            s.sendall(HALF_BODY if i % 2 else HALF_HEADERS)
            stalled.append((s, opened, i % 2))
        code, h = call(srv, "/health", timeout=5)
        assert code == 200 and h["connections"] == {"open": 65, "max": 80}  # the 64 and this one
        code, r = call(srv, "/plan", plan_body(), timeout=timeout)
        assert code == 200 and len(r["deltas"]) == SERVE_CEM.len_traj
        assert call(srv, "/health", timeout=5)[1]["connections"]["open"] >= 65  # the 64 were open all along
        for s, opened, half_body in stalled:
            closed, got = until_closed(s, opened + timeout + 3.0)
            assert closed - opened >= timeout - 0.02, "closed before its read timeout"
            if half_body:
                status, _, body = parse_response(got)
                assert status == 408 and "read timeout" in strict_json(body)["error"]
            else:
                assert got == b""  # a request line without its headers gets no answer
        assert wait_for(lambda: srv.open_connections == 0), srv.open_connections  # every slot released
        assert call(srv, "/plan", plan_body())[0] == 200
    finally:
        for s, _, _ in stalled:
            s.close()
        srv.shutdown()


def test_a_trickling_client_cannot_stretch_its_request_past_the_deadline(plan_service):
    """One header byte every 0.2 s: every single read is quick, yet the request as a whole must
    arrive within the read timeout, so the connection is closed at it."""
    timeout = 1.0
    srv = serving(plan_service, read_timeout_s=timeout)
    s = connect(srv)
    try:
        opened = time.monotonic()
        s.sendall(b"GET /health HTTP/1.1\r\nX-Slow: ")
        closed = None
        while closed is None and time.monotonic() - opened < timeout + 3.0:
            try:
                s.sendall(b"a")
                s.settimeout(0.2)
                if s.recv(1 << 16) == b"":
                    closed = time.monotonic()
            except TimeoutError:
                pass
            except (ConnectionResetError, BrokenPipeError):
                closed = time.monotonic()
        assert closed is not None, "a client trickling bytes kept its connection past the read timeout"
        assert timeout - 0.02 <= closed - opened <= timeout + 1.5
        assert call(srv, "/health")[0] == 200
    finally:
        s.close()
        srv.shutdown()


def test_keep_alive_connections_are_reused_then_closed_when_idle(plan_service):
    idle = 0.5
    srv = serving(plan_service, idle_timeout_s=idle, read_timeout_s=10.0)
    s = connect(srv)
    try:
        s.sendall(HEALTH)
        assert read_response(s)[0] == 200
        sent = time.monotonic()
        s.sendall(HEALTH)  # the same connection serves a second request
        status, headers, body = read_response(s)
        assert status == 200 and strict_json(body)["connections"]["open"] == 1
        assert headers.get("connection", "keep-alive").lower() != "close"
        closed, got = until_closed(s, sent + idle + 3.0)
        assert got == b"" and closed - sent >= idle - 0.02  # closed by the idle timeout, long before the read timeout
        assert wait_for(lambda: srv.open_connections == 0)
    finally:
        s.close()
        srv.shutdown()


def test_connections_over_the_maximum_get_503_at_once_and_slots_are_released(plan_service):
    srv = serving(plan_service, max_connections=3, read_timeout_s=20.0)
    held = [connect(srv) for _ in range(3)]
    try:
        assert wait_for(lambda: srv.open_connections == 3)
        extra = connect(srv)
        t0 = time.monotonic()
        extra.sendall(HEALTH)
        status, headers, body = read_response(extra)
        assert status == 503 and headers["connection"] == "close" and "open connections" in strict_json(body)["error"]
        assert until_closed(extra, t0 + 5)[0] - t0 < 1.0  # at once, not after any timeout
        extra.close()
        assert srv.open_connections == 3  # the refused one never took a slot
        for s in held:  # clients that leave release their slots (long before the 20 s timeout)
            s.close()
        assert wait_for(lambda: srv.open_connections == 0), srv.open_connections
        code, h = call(srv, "/health")
        assert code == 200 and h["connections"] == {"open": 1, "max": 3}
    finally:
        for s in held:
            s.close()
        srv.shutdown()


# ============================================================================ the token
TOKEN = "s3cret-token_42"


def http(srv, path, body=None, headers=None) -> tuple[int, dict, dict]:
    """-> (status, headers, strict-JSON body) of one request."""
    req = urllib.request.Request(srv.url + path, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, dict(r.headers), strict_json(r.read())
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), strict_json(e.read())


def test_the_token_guards_every_endpoint_but_health(plan_service):
    srv = serving(plan_service, token=TOKEN)
    try:
        code, _, h = http(srv, "/health")  # no token needed
        assert code == 200 and h["token_required"] is True
        for path, body in (("/plan", plan_body()), ("/rollout", {"context": [], "actions": [[0, 0, 0]]}),
                           ("/rank", plan_body()), ("/nope", None)):
            code, headers, r = http(srv, path, body)  # missing: 401 before anything else (even a 404)
            assert code == 401 and "Bearer" in r["error"], (path, r)
            assert headers["WWW-Authenticate"] == 'Bearer realm="mwm serve"'
            for wrong in (f"Bearer {TOKEN}x", f"Bearer {TOKEN[:-1]}", f"Basic {TOKEN}", TOKEN, "Bearer "):
                code, headers, r = http(srv, path, body, {"Authorization": wrong})
                assert code == 401, (path, wrong)
                assert headers["WWW-Authenticate"].startswith('Bearer realm="mwm serve"')
            code, headers, _ = http(srv, path, body, {"Authorization": f"Bearer {TOKEN}x"})
            assert 'error="invalid_token"' in headers["WWW-Authenticate"]
        code, _, r = http(srv, "/plan", plan_body(), {"Authorization": f"Bearer {TOKEN}"})
        assert code == 200 and len(r["deltas"]) == SERVE_CEM.len_traj
        assert http(srv, "/plan", plan_body(), {"Authorization": f"bearer  {TOKEN}"})[0] == 200  # the scheme is case-blind
        assert http(srv, "/nope", None, {"Authorization": f"Bearer {TOKEN}"})[0] == 404
    finally:
        srv.shutdown()


def test_a_bad_token_setting_is_refused():
    for bad in ("", "two words", "tab\there", "ünïcode"):
        with pytest.raises(MWMError, match="--token or MWM_SERVE_TOKEN"):
            ServeConfig(token=bad)
    assert "s3cret" not in repr(ServeConfig(token="s3cret"))  # never printed with the config
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(MWMError, match="read_timeout_s and idle_timeout_s"):
            ServeConfig(read_timeout_s=bad)
    with pytest.raises(MWMError, match="max_connections"):
        ServeConfig(max_connections=0)


# ============================================================================ reachable hosts
def test_loopback_hosts():
    for host in ("127.0.0.1", "127.8.9.10", "::1", "localhost"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "", "::", "192.168.1.20", "10.0.0.1", "8.8.8.8"):
        assert not is_loopback(host), host


def test_a_reachable_host_needs_a_token_or_insecure(plan_service, caplog):
    with pytest.raises(MWMError) as e:
        check_host(ServeConfig(host="0.0.0.0"))
    assert "--token" in str(e.value) and "--insecure" in str(e.value) and "'0.0.0.0'" in str(e.value)
    with pytest.raises(MWMError, match="--insecure"):
        Server(plan_service, dataclasses.replace(plan_service.cfg, host="0.0.0.0"))  # refused before binding
    assert check_host(ServeConfig(host="0.0.0.0", token=TOKEN)) is False
    assert check_host(ServeConfig(host="127.0.0.1")) is False
    assert check_host(ServeConfig(host="0.0.0.0", insecure=True)) is True
    with caplog.at_level(logging.WARNING, logger="mwmjax.serve"):
        srv = Server(plan_service, dataclasses.replace(plan_service.cfg, host="0.0.0.0", insecure=True))
    try:  # bound (and never served: no request leaves this machine)
        assert srv._http.server_address[0] == "0.0.0.0" and srv.port > 0
        assert any("without a token" in r.getMessage() for r in caplog.records)
    finally:
        srv.shutdown()


def nan_model_file(tmp_path, leaves: int = 2):
    """A tiny model with NaN in its first `leaves` parameter arrays (3 values each) and Inf in one more."""
    wm = tiny_model()
    flat, tree = jax.tree_util.tree_flatten(wm.params)
    for i in range(leaves):
        flat[i] = flat[i].reshape(-1).at[:3].set(jnp.nan).reshape(flat[i].shape)
    flat[leaves] = flat[leaves].reshape(-1).at[0].set(jnp.inf).reshape(flat[leaves].shape)
    path = tmp_path / "diverged.safetensors"
    save_model(path, wm.replace(params=jax.tree_util.tree_unflatten(tree, flat)))
    return path, 3 * leaves + 1, leaves + 1, len(flat) + len(jax.tree_util.tree_leaves(wm.tok_params))


def test_the_cli_refuses_a_reachable_host_without_a_token_and_a_diverged_model(tmp_path, capsys, monkeypatch):
    path, _, _, _ = nan_model_file(tmp_path)
    monkeypatch.delenv("MWM_SERVE_TOKEN", raising=False)
    args = ["serve", "--model", str(path), "--lpips-weights", "random", "--port", "0", "--host", "0.0.0.0"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused before the model is loaded: its warning never comes
        assert main(args) == 2
    err = capsys.readouterr().err
    assert "--token" in err and "--insecure" in err
    # The token from the environment passes the host check; the diverged model is refused next, before compiling.
    monkeypatch.setenv("MWM_SERVE_TOKEN", TOKEN)
    with pytest.warns(RuntimeWarning, match="not finite"):
        assert main(args) == 2
    err = capsys.readouterr().err
    assert "non-finite" in err and "--insecure" not in err


# ============================================================================ strict JSON, finite models
def test_non_finite_numbers_in_an_answer_are_written_as_null(plan_service):
    svc = plan_service
    real = svc.plan_batch

    def diverged(reqs):
        out = real(reqs)
        for r in out:
            r["score"], r["best_score"] = float("nan"), np.float32(-np.inf)
            r["deltas"][0][0] = float("inf")
        return out

    srv = serving(svc)
    svc.plan_batch = diverged
    try:
        s = connect(srv)
        body = json.dumps(plan_body()).encode()
        s.sendall(b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
                  % (len(body), body))
        status, _, raw = read_response(s)
        s.close()
        assert status == 200 and b"NaN" not in raw and b"Infinity" not in raw
        r = strict_json(raw)
        assert r["score"] is None and r["best_score"] is None and r["deltas"][0][0] is None
        assert all(np.isfinite(v) for v in r["deltas"][0][1:])  # finite values are kept
    finally:
        svc.plan_batch = real
        srv.shutdown()
    with pytest.raises(AssertionError, match="NaN"):  # the parser the tests use does refuse the literals
        strict_json(b'{"score": NaN}')


def test_nonfinite_count():
    tree = {"a": np.array([1.0, np.nan, np.inf, -np.inf], np.float32), "b": jnp.array([[jnp.nan, 0.0]]),
            "c": np.arange(4), "d": [np.array([np.nan, 1.0], jnp.bfloat16), np.float16(np.inf)], "e": None,
            "f": jnp.ones(3, jnp.int32)}
    assert nonfinite_count(tree) == 3 + 1 + 0 + 1 + 1
    assert nonfinite_count({"x": np.zeros((2, 3)), "y": jnp.ones(4)}) == 0
    assert nonfinite_count(tiny_model().params) == 0


def test_the_service_refuses_a_model_with_non_finite_parameters(tmp_path):
    path, n, arrays, total = nan_model_file(tmp_path)
    with pytest.warns(RuntimeWarning) as w:
        wm, _ = load_model(path)
    msg = str(w[0].message)
    assert str(path) in msg and f"{n} parameter values, in {arrays} of {total} arrays" in msg
    with pytest.raises(MWMError, match=f"refusing to serve a world model with {n} non-finite"):
        PlanService(wm, SERVE_CEM, PixelScorer(), ServeConfig(batch_sizes=(1,), rank_candidates=0))
    good = tmp_path / "finite.safetensors"
    save_model(good, tiny_model())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a finite model loads without a warning
        load_model(good)
