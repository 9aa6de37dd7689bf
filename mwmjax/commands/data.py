"""`mwm data`: dataset tools. Each sub-command lives in a module listed in DATA_SUBCOMMANDS that
exposes `register(data_sub)` (adds its parser to the `mwm data` sub-parsers and sets
`func(args) -> int`). `mwm data` alone is a usage error (exit status 2)."""

from __future__ import annotations

from data_tools import ingest, synth
from mwmjax.commands import data_check, data_stats

# Modules providing `mwm data <sub-command>`, in the order `mwm data --help` lists them.
# To add one (e.g. `mwm data merge`), import its module above and append it here.
DATA_SUBCOMMANDS = [ingest, synth, data_check, data_stats]


def register(sub):
    p = sub.add_parser("data", help="dataset tools: ingest robot logs into NWM-format trajectories",
                       description="Dataset tools: ingest robot logs, synthesise recordings in the built-in world, "
                                   "check a dataset.")
    data_sub = p.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    for module in DATA_SUBCOMMANDS:
        module.register(data_sub)
