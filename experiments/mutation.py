"""Mutation testing of one module against its fast tests (mutmut 3; `pip install -e ".[dev]"`).

    python experiments/mutation.py claims                 # a target of [tool.mwmjax.mutation] in pyproject.toml
    python experiments/mutation.py cem "mwmjax.planning.cem.x_plan_deltas__*"   # only these mutants
    python experiments/mutation.py cem --results           # the tally and the survivors of the last run
    python experiments/mutation.py cem --recheck           # each survivor against the tests as they are now
    python experiments/mutation.py stage1 "*init_state*" --recheck --tests tests/test_guard.py -k stage1   # other tests

A target runs in its own folder, mutation/TARGET/ (git ignores it): a pyproject.toml made of the
repository's [tool.mutmut] and [tool.pytest.ini_options] plus the target's file and test
arguments, and links to the sources; mutmut copies them into mutation/TARGET/mutants/ and runs,
for each mutant, the selected tests that reach the mutated function. `mutmut show NAME` and
`mutmut browse` work in that folder. Run it niced; each target's time is in docs/testing.md.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
LINKS = ("mwmjax", "tests", "experiments", "data_tools")


def _toml(value) -> str:
    return json.dumps(value, ensure_ascii=False)  # a JSON string / list / number / bool is valid TOML


def prepare(target: str) -> tuple[Path, dict]:
    """Write mutation/TARGET/ -> (its folder, the target's table: file, tests, functions)."""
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
    return folder, t


def results(folder: Path, env: dict) -> dict[str, str]:
    """{mutant name: status} of every mutant of the last run in folder."""
    out = subprocess.run(["mutmut", "results", "--all", "true"], cwd=folder, env=env, capture_output=True, text=True)
    pairs = (line.strip().rpartition(": ") for line in out.stdout.splitlines())
    return {name: status for name, _, status in pairs if name}


def tally(folder: Path, env: dict) -> dict:
    """-> {status: count} of the last run in folder, printing the survivors."""
    statuses = results(folder, env)
    counts = collections.Counter(statuses.values())
    survivors = [name for name, status in statuses.items() if status == "survived"]
    killed, total = counts["killed"], sum(counts.values()) - counts["not checked"] - counts["skipped"]
    print(json.dumps(dict(counts), sort_keys=True))
    if total:
        print(f"killed {killed} of {total} checked ({100 * killed / total:.1f} %)")
    for name in survivors:
        print("survived:", name)
    return dict(counts)


def mutant_edit(diff: str) -> tuple[str, str]:
    """`mutmut show` output -> (the original line, the mutated line) of a one-line mutant; a
    deleted line gives "". ValueError for a mutant that spans several lines."""
    lines = diff.splitlines()
    old = [x[1:] for x in lines if x.startswith("-") and not x.startswith("---")]
    new = [x[1:] for x in lines if x.startswith("+") and not x.startswith("+++")]
    if len(old) != 1 or len(new) > 1:
        raise ValueError(f"not a one-line mutant ({len(old)} lines out, {len(new)} in)")
    return old[0], new[0] if new else ""


def apply_edit(text: str, old: str, new: str, indent: str = "") -> str:
    """text with its one line indent + `old` replaced by indent + `new`; ValueError unless that line
    is there exactly once. `mutmut show` prints a method's body one level less indented than the
    file has it: a method's mutant needs indent "    "."""
    old, new = indent + old, (indent + new if new else new)
    lines = text.split("\n")
    hits = [i for i, x in enumerate(lines) if x == old]
    if len(hits) != 1:
        raise ValueError(f"the mutated line occurs {len(hits)} times in the source")
    lines[hits[0]] = new
    return "\n".join(lines)


def recheck(folder: Path, target: dict, env: dict, workers: int = 2, tests: list[str] | None = None,
            only: list[str] | None = None) -> dict:
    """Apply each survivor of the last run (those matching the globs `only`, if given) to a fresh
    copy of the package and run the target's tests as they are now (mutmut itself would not use
    tests added since its run), or the pytest arguments `tests` instead (for default-suite tests
    outside the target's fast selection): {name: status}."""
    survivors = [name for name, status in results(folder, env).items() if status == "survived"
                 and (not only or any(fnmatch.fnmatchcase(name, g) for g in only))]
    tests = target["tests"] if tests is None else tests

    def one(name):
        try:
            show = subprocess.run(["mutmut", "show", name], cwd=folder, env=env, capture_output=True, text=True).stdout
            old, new = mutant_edit(show)
            with tempfile.TemporaryDirectory(prefix="mwm-mutant-") as work:
                for d in ("mwmjax", "tests"):
                    shutil.copytree(ROOT / d, Path(work) / d, ignore=shutil.ignore_patterns("__pycache__"))
                src = Path(work) / target["file"]
                method = "ǁ" in name  # mutmut names a method's mutant xǁClassǁmethod__mutmut_N
                src.write_text(apply_edit(src.read_text(), old, new, "    " if method else ""))
                r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:randomly", "-p", "no:cacheprovider",
                                    *tests], cwd=work, env={**env, "PYTHONPATH": work}, capture_output=True, text=True)
            return name, "killed" if r.returncode else "survived"
        except ValueError as e:
            return name, f"not rechecked: {e}"

    out = {}
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for name, status in pool.map(one, survivors):
            out[name] = status
            print(f"{status}: {name}", flush=True)
    counts = collections.Counter(out.values())
    print(json.dumps(dict(counts), sort_keys=True))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target")
    ap.add_argument("mutants", nargs="*", help="mutant-name globs (default: the target's `functions`, else all)")
    ap.add_argument("--results", action="store_true", help="only print the tally of the last run")
    ap.add_argument("--recheck", action="store_true",
                    help="apply each survivor of the last run (those the mutant globs match, if given) to a copy of "
                         "the package and run the current tests")
    ap.add_argument("--tests", nargs=argparse.REMAINDER,
                    help="with --recheck, last: pytest arguments run instead of the target's tests")
    a = ap.parse_args(argv)
    folder, target = prepare(a.target)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the mutated copy must be what tests import
    # One persistent compile cache per target, shared by its mutants: a mutant changes the traced
    # program of its own function only (a new cache key), so everything else it compiles loads.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(folder / "jax-cache"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
    if a.recheck:
        recheck(folder, target, env, tests=a.tests, only=a.mutants)
        return 0
    if not a.results:
        rc = subprocess.run(["mutmut", "run", *(a.mutants or target.get("functions", []))], cwd=folder, env=env).returncode
        if rc:
            return rc
    tally(folder, env)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
