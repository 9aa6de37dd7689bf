"""`Server`: the service's HTTP front end (standard library only: http.server), and the worker
thread that batches requests for a `PlanService`.

The worker takes the first waiting request and gathers the /plan (or /rank) requests that
arrive within `batch_window_ms` of it, up to the largest of `batch_sizes`, into one service call
(each request keeps its own timing). Requests are validated in their handler thread and queued
for the single worker thread (a bounded queue), so /health always answers at once. A bad request
gets a 4xx JSON {"error": message}; an unexpected failure a 500; the server keeps serving either
way. Answers are strict JSON (RFC 8259): a non-finite number (NaN, ±Inf) is written as null.

Clients are bounded. Each connection has a thread; beyond `max_connections` open ones a new
connection is answered 503 at once and closed. A whole request, headers and body, must arrive
within `read_timeout_s` (a deadline over all its reads, so trickled bytes do not extend it; a
stalled body gets a 408), and an answer be taken within it; a kept-alive connection idle for
`idle_timeout_s` between requests is closed. With `token` set, every endpoint but GET /health
needs "Authorization: Bearer <token>" (compared in constant time; 401 otherwise). A host other
machines can reach needs a token, or `insecure=True` (`check_host`); TLS belongs in a reverse
proxy in front of a loopback-bound service.
"""

from __future__ import annotations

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
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from mwmjax.errors import MWMError
from mwmjax.files import jsonable
from mwmjax.serve.config import ServeConfig
from mwmjax.serve.parsing import RequestError, parse_body
from mwmjax.serve.service import PlanService

log = logging.getLogger("mwmjax.serve")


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
