"""`mwm demo [--quick] [--retrain] [--ablations] [--out DIR]`: the paper's comparison in the built-in world."""

from mwmjax.commands import options as O


def register(sub):
    p = sub.add_parser("demo", help="reproduce the paper's comparison in miniature in the built-in world")
    p.add_argument("--out", type=O.out_dir, default="demo_report", help="report folder")
    p.add_argument("--quick", action="store_true", help="the whole pipeline at toy size (about 1 minute; CI smoke test)")
    p.add_argument("--retrain", action="store_true", help="rebuild the demo models from nothing instead of the shipped ones")
    p.add_argument("--ablations", action="store_true", help="add ACC loss / context state / stage ablations")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from mwmjax.demo.run import run_demo

    res = run_demo(args.out, quick=args.quick, retrain=args.retrain, ablations=args.ablations, progress=not args.no_progress)
    print(f"report: {args.out}/report.md ({res['seconds']:.0f} s)")
    return 0
