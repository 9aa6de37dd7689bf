"""Compile time: JAX's persistent compilation cache, programs compiled ahead of time, and what
JAX reports about tracing and compiling.

The `mwm` command turns the persistent cache on (`enable_cache`, in `cache.compile_cache_dir()`),
so a second run of the same training, evaluation or service loads its executables from disk
instead of compiling them again. Within a process, `compiled` keeps the executables it compiled
ahead of time by signature, so every caller with the same shapes and static arguments (the
planner, the evaluation programs, the service) shares one compilation; `Program` is one such
executable with its argument shapes checked on each call.

`CompileTimer` sums the durations JAX itself reports for backend compilation (a cache hit
reports only the time to load the executable); `TraceCounter` counts the traces JAX reports, by
function name (a function traced again is about to be compiled again).
"""

from __future__ import annotations

import collections
import functools
import os
import time
from pathlib import Path

import jax

from mwmjax.errors import MWMError

OFF_VALUES = ("0", "false", "no", "off")
_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
_MAX_EXECUTABLES = 32


def cache_disabled_by_env() -> bool:
    """True when MWM_COMPILE_CACHE is 0 / false / no / off."""
    return os.environ.get("MWM_COMPILE_CACHE", "").strip().lower() in OFF_VALUES


def enable_cache(directory: Path) -> Path:
    """Point JAX's persistent compilation cache at `directory` (created here) unless the user
    already chose one (JAX_COMPILATION_CACHE_DIR or jax.config); returns the directory in use.

    Entries are kept for programs that took at least JAX's default of one second to compile.
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    directory = Path(directory).expanduser()
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    return directory


class _EventListener:
    """A context manager that hears JAX's duration events (`jax.monitoring`) while it is open;
    a subclass says what to do with each in `_listen(event, duration, **attributes)`."""

    def _listen(self, event: str, duration: float, **_):
        raise NotImplementedError

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)
        return False


class CompileTimer(_EventListener):
    """Context manager: `.seconds` is the backend compile time of everything compiled inside.

        with CompileTimer() as ct:
            step(state, batch).block_until_ready()
        print(f"compiled in {ct.seconds:.1f} s")
    """

    def __init__(self):
        self.seconds = 0.0
        self.count = 0

    def _listen(self, event: str, duration: float, **_):
        if event == _BACKEND_COMPILE_EVENT:
            self.seconds += duration
            self.count += 1


class TraceCounter(_EventListener):
    """Context manager: how many times JAX traced each jitted function inside, by function name
    (a top-level trace: a jitted function called or lowered outside any other trace). A trace
    happens whenever JAX has no compilation for a call's shapes and static arguments, so a count
    that stays 0 means every call reused one.

        with TraceCounter() as traces:
            cem_plan(...)
        assert traces["cem_core"] == 1
    """

    def __init__(self):
        self.counts: collections.Counter = collections.Counter()

    def __getitem__(self, name: str) -> int:
        return self.counts[name]

    def _listen(self, event: str, duration: float, fun_name: str = "", **_):
        if event == _TRACE_EVENT:
            self.counts[fun_name] += 1


def abstract(tree, dtype=None):
    """A jax.ShapeDtypeStruct for every leaf of `tree` (arrays or structs), in `dtype` if given."""
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(tuple(a.shape), dtype or a.dtype), tree)


def shapes(tree):
    """The shape of every leaf of `tree`, as a tree of tuples."""
    return jax.tree_util.tree_map(lambda a: tuple(a.shape), tree)


def compiled(fn, args: tuple, **static):
    """`fn` (a jitted function) compiled ahead of time for the shapes and dtypes of `args` (arrays
    or jax.ShapeDtypeStruct) and these static arguments: (executable taking `args`, compile
    seconds). The last 32 signatures are kept, so callers with the same one share one compilation
    (and its compile seconds)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    return _compile(fn, tuple(sorted(static.items())), tree, tuple(abstract(leaves)))


@functools.lru_cache(maxsize=_MAX_EXECUTABLES)
def _compile(fn, static: tuple, tree, leaves: tuple):
    t0 = time.perf_counter()
    exe = fn.lower(*jax.tree_util.tree_unflatten(tree, leaves), **dict(static)).compile()
    return exe, time.perf_counter() - t0


class Program:
    """`fn` compiled ahead of time for the signature of `args` (`compiled`), called with arguments
    of that signature. `checked` ({argument position: name}) names the arguments a caller can get
    wrong: a call whose checked argument has other shapes raises an MWMError naming the first that
    differs (XLA's own error names neither the argument nor its meaning). `compile_s`: the shared
    executable's compile seconds."""

    def __init__(self, what: str, fn, args: tuple, checked: dict[int, str], **static):
        self.what, self.checked = what, checked
        self.executable, self.compile_s = compiled(fn, args, **static)
        self.shapes = {i: shapes(args[i]) for i in checked}

    def __call__(self, *args):
        for i, name in self.checked.items():
            got = shapes(args[i])
            if got != self.shapes[i]:
                raise MWMError(f"this {self.what} was compiled for {name} {self.shapes[i]}, got {got}")
        return self.executable(*args)
