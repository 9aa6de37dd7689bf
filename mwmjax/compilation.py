"""Compile time: JAX's persistent compilation cache, and the seconds XLA spends compiling.

The `mwm` command turns the cache on (`enable_cache`, in `cache.compile_cache_dir()`), so a
second run of the same training, evaluation or service loads its executables from disk instead
of compiling them again. `CompileTimer` sums the durations JAX itself reports for backend
compilation (a cache hit reports only the time to load the executable).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

OFF_VALUES = ("0", "false", "no", "off")
_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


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


class CompileTimer:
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

    def __enter__(self) -> CompileTimer:
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)
        return False
