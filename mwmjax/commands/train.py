"""`mwm train stage1|acc --config YAML --out DIR [--resume] [--steps N] [--set section.key=value ...]`."""

from __future__ import annotations

import json


def _set(cfg: dict, assignment: str) -> None:
    import yaml

    from mwmjax.errors import MWMError

    if "=" not in assignment:
        raise MWMError(f"--set expects section.key=value, got {assignment!r}")
    path, value = assignment.split("=", 1)
    node = cfg
    keys = path.split(".")
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = yaml.safe_load(value)


def register(sub):
    p = sub.add_parser("train", help="Stage I pretraining or Stage II ACC + ICSD post-training")
    tsub = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for stage, help_ in (("stage1", "teacher-forced diffusion pretraining of the CDiT"),
                         ("acc", "ACC + ICSD post-training of LoRA adapters on a frozen base model")):
        q = tsub.add_parser(stage, help=help_)
        q.add_argument("--config", required=True, help="run config YAML (see experiments/configs/)")
        q.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl, samples/, model)")
        q.add_argument("--resume", action="store_true", help="continue bit-for-bit from OUT/checkpoint.safetensors")
        q.add_argument("--steps", type=int, default=None, help="stop after this many total steps")
        q.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a config value")
        q.add_argument("--no-progress", action="store_true", help="no progress bar")
        q.set_defaults(func=run)


def run(args) -> int:
    import yaml
    from pathlib import Path

    from mwmjax.errors import MWMError
    from mwmjax.train import loop
    from mwmjax.train.parallel import init_distributed

    path = Path(args.config)
    if not path.exists():
        raise MWMError(f"config {path} does not exist (see experiments/configs/)")
    cfg = yaml.safe_load(path.read_text()) or {}
    stage = cfg.get("stage", args.stage)
    if stage != args.stage:
        raise MWMError(f"{path} is a {stage!r} config; run it with `mwm train {stage}`")
    for a in args.set:
        _set(cfg, a)
    init_distributed()
    fn = loop.run_stage1 if args.stage == "stage1" else loop.run_acc
    out = fn(cfg, args.out, resume=args.resume, max_steps=args.steps, progress=not args.no_progress)
    print(json.dumps({"step": out["step"], "model": out["model"], **{k: round(v, 6) for k, v in out["last"].items()}}))
    return 0
