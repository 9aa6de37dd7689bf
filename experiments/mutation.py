"""Mutation testing of one module against its fast tests (mutmut 3; `pip install -e ".[dev]"`).

    python experiments/mutation.py claims                 # a target of [tool.mwmjax.mutation] in pyproject.toml
    python experiments/mutation.py plan "mwmjax.plan.x_plan_deltas__*"   # only these mutants
    python experiments/mutation.py plan --results          # the tally and the survivors of the last run

A target runs in its own folder, mutation/TARGET/ (git ignores it): a pyproject.toml made of the
repository's [tool.mutmut] and [tool.pytest.ini_options] plus the target's file and test
arguments, and links to the sources; mutmut copies them into mutation/TARGET/mutants/ and runs,
for each mutant, the selected tests that reach the mutated function. `mutmut show NAME` and
`mutmut browse` work in that folder. Run it niced; each target's time is in docs/testing.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
LINKS = ("mwmjax", "tests", "experiments", "data_tools")


def _toml(value) -> str:
    return json.dumps(value, ensure_ascii=False)  # a JSON string / list / number / bool is valid TOML


def prepare(target: str) -> tuple[Path, list[str]]:
    """Write mutation/TARGET/ -> (its folder, the target's default mutant-name globs)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    targets = project["tool"]["mwmjax"]["mutation"]
    if target not in targets:
        sys.exit(f"mutation: no target {target!r}; choose one of {', '.join(targets)}")
    t = targets[target]
    settings = {**project["tool"]["mutmut"], "only_mutate": [t["file"]],
                "pytest_add_cli_args_test_selection": t["tests"]}
    pytest_opts = project["tool"]["pytest"]["ini_options"]
    folder = ROOT / "mutation" / target
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# written by experiments/mutation.py; edit pyproject.toml instead", "[tool.mutmut]"]
    lines += [f"{k} = {_toml(v)}" for k, v in settings.items()]
    lines += ["", "[tool.pytest.ini_options]"] + [f"{k} = {_toml(v)}" for k, v in pytest_opts.items()]
    (folder / "pyproject.toml").write_text("\n".join(lines) + "\n")
    for name in LINKS:
        link = folder / name
        if not link.is_symlink():
            link.symlink_to(ROOT / name, target_is_directory=True)
    return folder, list(t.get("functions", []))


def tally(folder: Path, env: dict) -> dict:
    """-> {status: count} of the last run in folder, printing the survivors."""
    out = subprocess.run(["mutmut", "results", "--all", "true"], cwd=folder, env=env, capture_output=True, text=True)
    counts, survivors = collections.Counter(), []
    for line in out.stdout.splitlines():
        name, _, status = line.strip().rpartition(": ")
        if name:
            counts[status] += 1
            if status == "survived":
                survivors.append(name)
    killed, total = counts["killed"], sum(counts.values()) - counts["not checked"] - counts["skipped"]
    print(json.dumps(dict(counts), sort_keys=True))
    if total:
        print(f"killed {killed} of {total} checked ({100 * killed / total:.1f} %)")
    for name in survivors:
        print("survived:", name)
    return dict(counts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target")
    ap.add_argument("mutants", nargs="*", help="mutant-name globs (default: the target's `functions`, else all)")
    ap.add_argument("--results", action="store_true", help="only print the tally of the last run")
    a = ap.parse_args(argv)
    folder, functions = prepare(a.target)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the mutated copy must be what tests import
    # One persistent compile cache per target, shared by its mutants: a mutant changes the traced
    # program of its own function only (a new cache key), so everything else it compiles loads.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(folder / "jax-cache"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
    if not a.results:
        rc = subprocess.run(["mutmut", "run", *(a.mutants or functions)], cwd=folder, env=env).returncode
        if rc:
            return rc
    tally(folder, env)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
