"""The `mwm` command. Each sub-command lives in `mwmjax/commands/<name>.py` and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int | None`. Every parser
is a `commands.options.Parser` (help shows each option's default; see that module for the
conventions). Exit status: 0 done, 2 a usage error or an MWMError, 130 interrupted; a command may
return another (1: `mwm data check` found bad data). A process of a run of several processes
(mwmjax.distributed) exits at once after its error line, tagged with its id: 1 for an error
other than MWMError (most often a peer that died)."""

from __future__ import annotations

import os
import sys
import traceback

from mwmjax import __version__, distributed
from mwmjax.commands import data, demo, export, model, plot, serve, sweep, train, version, weights
from mwmjax.commands import eval as evaluate  # `eval` would shadow the builtin
from mwmjax.commands.options import Parser
from mwmjax.errors import MWMError

# Sub-command modules, in the order `mwm --help` lists them.
COMMAND_MODULES = [version, data, weights, train, sweep, plot, demo, evaluate, serve, export, model]


def build_parser() -> Parser:
    parser = Parser(
        prog="mwm",
        description="Mobile World Models in pure JAX: train, post-train, evaluate and plan with navigation world models.",
    )
    parser.add_argument("--version", action="version", version=f"mwmjax {__version__}")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not keep compiled programs in $MWM_HOME/jax (also: MWM_COMPILE_CACHE=0)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def setup_compile_cache(disabled: bool = False):
    """Turn on JAX's persistent compilation cache in $MWM_HOME/jax unless `--no-compile-cache`
    or MWM_COMPILE_CACHE=0; returns the directory in use, or None."""
    from mwmjax import cache, compilation

    if disabled or compilation.cache_disabled_by_env():
        return None
    return compilation.enable_cache(cache.compile_cache_dir())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version (0) or a usage error (2), already printed
        return e.code if isinstance(e.code, int) else 2
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        setup_compile_cache(args.no_compile_cache)
        rc = args.func(args)
    except MWMError as e:
        return _stop(f"error: {e}", 2)
    except KeyboardInterrupt:
        return _stop("interrupted", 130)
    except Exception as e:
        if not distributed.joined():
            raise
        traceback.print_exc()
        return _stop(f"error: {distributed.failure(e)}", 1)
    return int(rc or 0)


def _stop(message: str, rc: int) -> int:
    """Print "mwm: <message>" and return rc. A process of a run of several processes (its line
    tagged with its id) exits here at once: JAX's orderly shutdown would wait for peers that may
    be gone, then abort."""
    if not distributed.joined():
        print(f"mwm: {message}", file=sys.stderr)
        return rc
    print(f"mwm: {distributed.tag()}{message}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
