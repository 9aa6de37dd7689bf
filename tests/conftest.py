import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
# experiments/ (scripts beside the package, not installed) is imported by the tests that check
# them: from this checkout, whether the suite runs as `pytest` or `python -m pytest`.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# `mwm` keeps compiled programs in $MWM_HOME/jax; tests that run the CLI (in process or as a
# subprocess) must not write there. tests/test_compilation.py turns it on where it checks it.
os.environ["MWM_COMPILE_CACHE"] = "0"
# Instead, one persistent compile cache per test session, in a fresh temporary folder (set before
# JAX is imported; subprocesses inherit it): many tests compile the same small programs (the same
# training step in a fresh closure, run after run), and every compilation after the first loads
# the executable. The folder starts empty and is removed at exit, so no session loads programs
# an earlier checkout compiled. A user's own JAX_COMPILATION_CACHE_DIR is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="mwmjax-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
# Most of the suite's time is XLA compiling hundreds of small programs that then run once or a few
# times. LLVM's optimisation level 1 (XLA's CPU default is 2) compiles them faster and, as
# measured, runs the suite's heaviest programs no slower: on 2 cores the default suite took 11.5 min
# at level 2 and 9.8 min at level 1 (docs/testing.md). The programs and XLA's own passes are the
# same; LLVM optimises the machine code less (where it fuses multiply-adds differently, results may
# differ in the last bits). Subprocesses inherit it. Test at XLA's default with
# XLA_FLAGS=--xla_backend_optimization_level=2.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()


def pytest_collection_modifyitems(config, items):
    """The tests marked `long` first, the rest in their order: with `-n 2` a long test collected
    near the end would run alone while the other worker idles."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


@pytest.fixture(scope="session")
def fixtures() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def wm():
    """The tiny random world model of tests/models.py (one per session: tests must not change it)."""
    from models import tiny_model

    return tiny_model()


@pytest.fixture(scope="session")
def ctx():
    """(E=2, ctx=4, 8, 8, 12) context latents for `wm`."""
    import jax.numpy as jnp
    import numpy as np

    return jnp.asarray(np.random.default_rng(7).normal(size=(2, 4, 8, 8, 12)), jnp.float32)


@pytest.fixture(scope="session")
def plan_service():
    """The tiny model's PlanService with models.SERVE_CEM, compiled once per session for the
    service tests (test_serve*.py), which start Servers of their own on it; a test that
    replaces one of its methods restores it."""
    from mwmjax.planning.scorers import PixelScorer
    from mwmjax.serve.config import ServeConfig
    from mwmjax.serve.service import PlanService

    from models import SERVE_CEM, tiny_model

    return PlanService(tiny_model(), SERVE_CEM, PixelScorer(), ServeConfig(
        port=0, max_body_bytes=200_000, rollout_steps=3, queue_size=1, batch_sizes=(1, 4), rank_candidates=4))



@pytest.fixture
def as_process_0_of_2():
    """run(fn) -> what fn() returns as process 0 of a run of 2 processes, in this one process:
    fn runs first as process 1 until its first `distributed.gather` (its share of the work,
    kept), then as process 0, whose gather gets [its own value, process 1's]. For programs with
    one gather (the evaluations: the samples split, the results joined)."""
    from mwmjax import distributed

    class Gathered(Exception):
        pass

    def run(fn):
        shares = []

        def keep(value):
            shares.append(value)
            raise Gathered

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(distributed, "process_count", lambda: 2)
            mp.setattr(distributed, "process_index", lambda: 1)
            mp.setattr(distributed, "gather", keep)
            with pytest.raises(Gathered):
                fn()
            mp.setattr(distributed, "process_index", lambda: 0)
            mp.setattr(distributed, "gather", lambda value: [value, shares[0]])
            return fn()

    return run
