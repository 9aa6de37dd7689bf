"""`mwm serve`: the planning / ranking / rollout HTTP service (mwmjax.serve) for a robot, batching
the requests that arrive together. Options left out take `ServeConfig`'s defaults (mwmjax.serve.config) and the
paper's on-robot CEM setting (`planning.cem.ROBOT_CEM`)."""

from __future__ import annotations

import os

from mwmjax.commands import options as O
from mwmjax.commands.eval import add_cem_args, add_model_args, cem_config, load_lpips, load_model

# option dest -> ServeConfig field
SERVE_OPTIONS = {"host": "host", "port": "port", "rollout_steps": "rollout_steps", "queue_size": "queue_size",
                 "batch_window_ms": "batch_window_ms", "batch_sizes": "batch_sizes", "rank_candidates": "rank_candidates",
                 "read_timeout": "read_timeout_s", "idle_timeout": "idle_timeout_s", "max_connections": "max_connections"}

TOKEN_ENV = "MWM_SERVE_TOKEN"


def register(sub):
    p = sub.add_parser("serve", help="serve POST /plan, /rank, /rollout and GET /health over HTTP")
    add_model_args(p)
    p.add_argument("--host", help="bind address (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, help="TCP port to listen on (0: any free port)")
    p.add_argument("--rollout-steps", type=int, help="longest action list /rollout accepts (compiled for it)")
    mb = p.add_argument("--max-body-mb", type=float, help="largest request body in MiB")
    mb.shown_default = O.FieldDefault("mwmjax.serve.config:ServeConfig", "max_body_bytes", lambda b: b / 2**20)
    p.add_argument("--queue-size", type=int, help="requests waiting beyond which /plan and /rollout answer 503")
    p.add_argument("--batch-window-ms", type=float,
                   help="how long to wait for more /plan or /rank requests to batch with the first (0: no wait)")
    p.add_argument("--batch-sizes", type=O.listed(int, "N,..."),
                   help="episode counts the planner is compiled for at start-up, e.g. 1,2,4,8 (the largest is the max batch)")
    p.add_argument("--rank-candidates", type=int, help="candidates per /rank request it is compiled for (0: no /rank)")
    p.add_argument("--preprocess", action="store_true",
                   help="accept images of any size (NWM's centre-crop to 4:3 and resize) instead of exactly the model's")
    p.add_argument("--read-timeout", type=float,
                   help="seconds a client has to send a whole request (headers and body) and to take an answer")
    p.add_argument("--idle-timeout", type=float, help="seconds a kept-alive connection may wait between requests")
    p.add_argument("--max-connections", type=int, help="open connections beyond which a new one is answered 503")
    p.add_argument("--token", help=f"require 'Authorization: Bearer TOKEN' on every endpoint but /health (default: ${TOKEN_ENV}, "
                                   "which keeps it out of the process list)")
    p.add_argument("--insecure", action="store_true", help="allow a --host other machines can reach without a token")
    add_cem_args(p, "robot")
    O.link_defaults(p, "mwmjax.serve.config:ServeConfig", SERVE_OPTIONS)
    p.set_defaults(func=run)


def run(a) -> int:
    from mwmjax.planning.scorers import LPIPSScorer
    from mwmjax.serve.config import ServeConfig
    from mwmjax.serve.server import Server, check_host
    from mwmjax.serve.service import PlanService

    kw = O.given(a, SERVE_OPTIONS)
    if a.max_body_mb is not None:
        kw["max_body_bytes"] = int(a.max_body_mb * 2**20)
    token = a.token if a.token is not None else os.environ.get(TOKEN_ENV)
    sc = ServeConfig(preprocess=a.preprocess, seed=a.seed, token=token, insecure=a.insecure, **kw)
    check_host(sc)  # before anything loads or compiles
    cem = cem_config(a)
    params, cfg, _ = load_lpips(a)
    wm = load_model(a)
    print(f"mwm serve: compiling the planner for batches of {', '.join(map(str, sc.batch_sizes))}, the ranker and the "
          "rollout ...", flush=True)
    svc = PlanService(wm, cem, LPIPSScorer(params, cfg), sc)
    srv = Server(svc)
    for kind, by in svc.compile_times.items():
        if by:
            print(f"mwm serve: compiled {kind}: " + ", ".join(f"batch {b} {s:.1f} s" for b, s in by.items()), flush=True)
    print(f"mwm serve: ready in {svc.compile_s:.1f} s on {srv.url} (GET /health, POST /plan, /rank, /rollout; batching "
          f"window {sc.batch_window_ms:g} ms; token {'required' if sc.token else 'off'})", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.shutdown()
    return 0
