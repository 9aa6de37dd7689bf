"""`mwm train stage1|acc|vae --config YAML --out DIR [--resume] [--steps N] [--set section.key=value ...]`."""

from __future__ import annotations

from importlib import resources

from mwmjax.commands import options as O
from mwmjax.train.stages import STAGES

CONFIG_HELP = ("run config: a YAML file (see experiments/configs/) or a shipped one by name ("
               + ", ".join(sorted(p.name[:-5] for p in (resources.files("mwmjax") / "configs").iterdir()
                                  if p.name.endswith(".yaml"))) + ")")
SET_HELP = ("override a config value (YAML syntax), e.g. acc.lr=1e-4 or acc.lora.r=16; repeatable; "
            "init.world_model also takes a shipped model name (world64:stage1)")


def register(sub):
    p = sub.add_parser("train", help="Stage I pretraining, Stage II ACC + ICSD post-training, or the VAE tokenizer")
    tsub = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for stage, entry in STAGES.items():
        q = tsub.add_parser(stage, help=entry.summary)
        q.add_argument("--config", required=True, metavar="CONFIG", help=CONFIG_HELP)
        q.add_argument("--out", type=O.out_dir, required=True,
                       help="run directory (checkpoints, metrics.jsonl, samples/, model)")
        q.add_argument("--resume", action="store_true", help="continue bit-for-bit from OUT/checkpoint.safetensors")
        q.add_argument("--steps", type=int, default=None,
                       help="stop after this many total steps (default: the config's train/acc/vae.steps)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
        add_run_flags(q, stop="stop the run, its last checkpoint and model kept as they were",
                      events="OUT/tensorboard/")
        O.add_launch_args(q)
        q.set_defaults(func=run)


def add_run_flags(q, stop: str, events: str) -> None:
    """--on-nonfinite, --log and --no-progress, as `mwm train` and `mwm sweep` take them; `stop` says
    what "stop" does there, `events` where the TensorBoard files go."""
    q.add_argument("--on-nonfinite", choices=("stop", "skip"), default=None,
                   help=f"a step whose loss, gradient norm or parameters are NaN or Inf: {stop}, or skip the update "
                        "(default: the config's on_nonfinite, stop unless it sets one)")
    q.add_argument("--log", action="append", choices=("tensorboard",), default=[], metavar="SINK",
                   help=f"also log the metrics rows to SINK: tensorboard (event files in {events}); metrics.jsonl is "
                        "always written; repeatable")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")


def flag_settings(args) -> list[str]:
    """`--on-nonfinite` (in the stage's config section) and `--log` as `--set` values; none for flags not given."""
    out = [] if args.on_nonfinite is None else [f"{STAGES[args.stage].section}.on_nonfinite={args.on_nonfinite}"]
    return out + [f"log.{sink}=true" for sink in dict.fromkeys(args.log)]


def stage_config(args, command: str):
    """The run's config: --config with --set and the flags applied, refused if it is another
    stage's (`mwm COMMAND STAGE` names the right one); then this process joins the run (--coordinator …)."""
    from mwmjax.config import override
    from mwmjax.errors import MWMError
    from mwmjax.train.config import load_config

    cfg = load_config(args.config)
    if cfg.stage not in (None, args.stage):
        raise MWMError(f"{args.config} is a {cfg.stage!r} config; run it with `mwm {command} {cfg.stage}`")
    cfg = override(cfg, *args.set, *flag_settings(args))
    O.launch(args)
    return cfg


def process_field() -> dict:
    """{"process": I} to start a command's summary line with in a run of several processes, else {}."""
    from mwmjax import distributed

    return {"process": distributed.process_index()} if distributed.process_count() > 1 else {}


def run(args) -> int:
    from mwmjax.files import json_text
    from mwmjax.train import loop

    cfg = stage_config(args, "train")
    out = loop.train(args.stage, cfg, args.out, resume=args.resume, max_steps=args.steps, progress=not args.no_progress)
    print(json_text({**process_field(), "step": out["step"], "model": out["model"], "compile_s": round(out["compile_s"], 2),
                     **{k: round(v, 6) for k, v in out["last"].items()}}))
    return 0
