"""`mwm sweep stage1|acc --config CFG --grid KEY=V1,V2,... [--grid ...] --seeds N --out DIR [--set KEY=VALUE ...]`."""

from __future__ import annotations

import json

from mwmjax.commands import options as O
from mwmjax.commands.train import CONFIG_HELP, add_run_flags
from mwmjax.train.stages import STAGES


def register(sub):
    p = sub.add_parser("sweep", help="train a grid of settings x seeds as stacked runs, one compiled step per group")
    ssub = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for stage, entry in STAGES.items():
        if entry.sweep is None:
            continue
        q = ssub.add_parser(stage, help=entry.sweep)
        q.add_argument("--config", required=True, metavar="CONFIG", help="base " + CONFIG_HELP)
        q.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="a setting and its values; several --grid make the product, e.g. train.lr=3e-4,1e-3")
        q.add_argument("--seeds", type=int, default=1, help="seeds per grid point: the config's seed + 0..N-1")
        q.add_argument("--out", type=O.out_dir, required=True,
                       help="sweep directory (runs/<name>/, groups/, sweep.json, sweep.md)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config value for every run (YAML syntax); repeatable")
        q.add_argument("--steps", type=int, default=None,
                       help="stop every run after this many total steps (default: the config's train/acc.steps)")
        q.add_argument("--devices", type=int, default=None,
                       help="devices of the runs x data mesh (default: the config's train/acc.devices; 0: all)")
        q.add_argument("--resume", action="store_true", help="continue the sweep in OUT from its group checkpoints")
        add_run_flags(q, stop="freeze that run (the others go on)", events="OUT/runs/<name>/tensorboard/")
        O.add_launch_args(q)
        q.set_defaults(func=run)


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """["train.lr=3e-4,1e-3", ...] -> {"train.lr": ["3e-4", "1e-3"], ...} (values stay YAML text)."""
    from mwmjax.errors import MWMError

    grid: dict[str, list[str]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise MWMError(f"--grid takes KEY=V1,V2,..., got {item!r}")
        if key in grid:
            raise MWMError(f"--grid {key} is given twice; list all its values in one --grid")
        grid[key] = [v.strip() for v in values.split(",") if v.strip()]
    return grid


def run(args) -> int:
    from mwmjax.commands.train import process_field, stage_config
    from mwmjax.train import sweep

    cfg = stage_config(args, "sweep")
    summary = sweep.run_sweep(args.stage, cfg, parse_grid(args.grid), args.seeds, args.out, resume=args.resume,
                              max_steps=args.steps, devices=args.devices, progress=not args.no_progress)
    diverged = [r["name"] for r in summary["runs"] if "diverged" in r]
    print(json.dumps({**process_field(), "runs": len(summary["runs"]), "groups": len(summary["groups"]),
                      "compiles": summary["compiles"], "diverged": diverged, "sweep": f"{args.out}/sweep.json"}))
    return 0
