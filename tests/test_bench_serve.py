"""experiments/bench_serve.py --quick: the serving benchmark runs end to end (a smoke run on a
tiny model), the robots sent together are answered in one batch, and the table is printed.
Slow (about 35 CPU-seconds, two planner compilations); the batching itself is tested in the
default suite by test_serve.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "bench_serve.py"


@pytest.mark.slow
def test_bench_serve_quick(capsys):
    spec = importlib.util.spec_from_file_location("bench_serve", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = mod.main(["--quick", "--robots", "4", "--rounds", "1", "--window-ms", "500"])
    out = capsys.readouterr().out
    assert "| robots | in turn (s) | together (s)" in out and "compile at start-up: batch 1" in out
    assert r["largest_batch"] == 4 and set(r["compile"]) == {1, 4}
    assert r["in_turn_s"] > 0 and r["together_s"] > 0
