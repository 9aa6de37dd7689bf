"""`mwm export plan --model M --out DIR`: the CEM planner, with the model's and the scorer's
weights, as a `jax.export` program for cpu, cuda and tpu (mwmjax.export), which a robot runs
with `jax.export.deserialize` and no mwmjax installed."""

from __future__ import annotations

from mwmjax.commands import options as O
from mwmjax.commands.eval import add_cem_args, add_model_args, cem_config, load_lpips, load_model

PLATFORMS = ("cpu", "cuda", "tpu", "rocm")


def register(sub):
    p = sub.add_parser("export", help="write a portable compiled program (jax.export) for robots and other hosts")
    esub = p.add_subparsers(dest="program", metavar="PROGRAM", required=True)
    q = esub.add_parser("plan", help="the CEM planner on images: (context, goal, keys) -> plan",
                        description="Writes OUT/plan.jaxexport (the serialized program, the model's and LPIPS's weights "
                                    "inside) and OUT/plan.json (platforms, shapes, which attention the cuda path holds, "
                                    "the CEM setting, sha256). Load it with jax.export.deserialize(bytearray(bytes)) and "
                                    "call .call(context, goal, keys).")
    add_model_args(q)
    q.add_argument("--out", type=O.out_dir, required=True, help="folder for plan.jaxexport and plan.json")
    q.add_argument("--episodes", type=int, default=1, help="episodes E planned per call (the program's batch)")
    q.add_argument("--platforms", type=O.listed(str, "NAME,...", PLATFORMS), default="cpu,cuda,tpu",
                   help="platforms the program is lowered for")
    add_cem_args(q, "robot")
    q.set_defaults(func=run)


def run(a) -> int:
    import dataclasses
    import json
    from pathlib import Path

    import jax

    from mwmjax import export as X
    from mwmjax.errors import MWMError
    from mwmjax.planning.rollout import model_image_hw
    from mwmjax.planning.scorers import LPIPSScorer

    if a.episodes < 1:
        raise MWMError(f"--episodes must be >= 1, got {a.episodes}")
    cem = cem_config(a)
    params, cfg, _ = load_lpips(a)
    wm = load_model(a)
    h, w = model_image_hw(wm)
    e, c = a.episodes, wm.cfg.context_size
    args = (jax.ShapeDtypeStruct((e, c, h, w, 3), "float32"), jax.ShapeDtypeStruct((e, h, w, 3), "float32"),
            jax.ShapeDtypeStruct((e, 2), "uint32"))
    exported = X.export_program(X.plan_program(wm, cem, LPIPSScorer(params, cfg)), args, a.platforms)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    info = X.describe(exported, "plan", model=a.model.text, adapters=[str(p) for p in a.adapter or ()],
                      cem={k: v for k, v in dataclasses.asdict(cem).items() if k != "sampler"}, sampler=cem.sampler.text,
                      inputs_are="context (E, ctx, H, W, 3) and goal (E, H, W, 3) images in [-1, 1]; keys (E, 2) uint32 "
                                 "(jax.random.split(jax.random.PRNGKey(seed), E))",
                      outputs_are=list(X.PLAN_OUTPUTS))
    path = X.save(out / "plan.jaxexport", exported, info)
    print(json.dumps({"program": str(path), "platforms": list(exported.platforms),
                      "cuda_attention": info["cuda_attention"], "bytes": path.stat().st_size}))
    return 0
