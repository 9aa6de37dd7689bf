"""`mwm serve`: the planning / rollout HTTP service (mwmjax.serve) for a robot. Options left out
take `serve.ServeConfig`'s defaults and the paper's on-robot CEM setting (`plan.ROBOT_CEM`)."""

from __future__ import annotations

from mwmjax.commands.eval import add_cem_args, add_model_args, cem_config, given, load_lpips, load_model


def register(sub):
    p = sub.add_parser("serve", help="serve POST /plan, POST /rollout and GET /health over HTTP")
    add_model_args(p)
    p.add_argument("--host", help="bind address (default localhost only)")
    p.add_argument("--port", type=int, help="0 picks a free port")
    p.add_argument("--rollout-steps", type=int, help="longest action list /rollout accepts (compiled for it)")
    p.add_argument("--max-body-mb", type=float, help="largest request body")
    p.add_argument("--queue-size", type=int, help="requests waiting beyond which /plan and /rollout answer 503")
    p.add_argument("--preprocess", action="store_true",
                   help="accept images of any size (NWM's centre-crop to 4:3 and resize) instead of exactly the model's")
    add_cem_args(p, "robot")
    p.set_defaults(func=run)


def run(a) -> int:
    from mwmjax.plan import LPIPSScorer
    from mwmjax.serve import PlanService, ServeConfig, Server

    wm = load_model(a)
    params, cfg, _ = load_lpips(a)
    kw = given(a, {"host": "host", "port": "port", "rollout_steps": "rollout_steps", "queue_size": "queue_size"})
    if a.max_body_mb is not None:
        kw["max_body_bytes"] = int(a.max_body_mb * 2**20)
    sc = ServeConfig(preprocess=a.preprocess, seed=a.seed, **kw)
    print("mwm serve: compiling the planner and the rollout ...", flush=True)
    svc = PlanService(wm, cem_config(a), LPIPSScorer(params, cfg), sc)
    srv = Server(svc)
    print(f"mwm serve: ready in {svc.compile_s:.1f} s on {srv.url} (GET /health, POST /plan, POST /rollout)", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.shutdown()
    return 0
