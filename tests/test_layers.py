"""Layers point down: every import inside mwmjax/ (at module level or inside a function) goes to
a module of the same or a lower layer, the import graph has no cycle, and the library never
imports the tools beside the package (data_tools/, experiments/) — only the command line may."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "mwmjax"
TOOLS = {"data_tools", "experiments"}
CLI = ("mwmjax.cli", "mwmjax.commands")

# Lowest first. A module is placed by its longest matching prefix.
LAYERS = [
    ("foundations", ["mwmjax", "mwmjax.errors", "mwmjax.config", "mwmjax.files", "mwmjax.cache", "mwmjax.shipped"]),
    ("maths, data and the world", ["mwmjax.nn", "mwmjax.diffusion", "mwmjax.optim", "mwmjax.data",
                                   "mwmjax.checkpoints.torch_load", "mwmjax.checkpoints.torch_save",
                                   "mwmjax.checkpoints.tensors", "mwmjax.checkpoints.numpy_pickle", "mwmjax.sim"]),
    ("models", ["mwmjax.cdit", "mwmjax.vae", "mwmjax.lpips", "mwmjax.tokenizer", "mwmjax.lora", "mwmjax.model",
                "mwmjax.checkpoints"]),
    ("training, planning, evaluation", ["mwmjax.train", "mwmjax.planning", "mwmjax.evaluate", "mwmjax.metrics",
                                        "mwmjax.weights"]),
    ("programs", ["mwmjax.demo", "mwmjax.serve", "mwmjax.export"]),
    ("command line", ["mwmjax.cli", "mwmjax.commands"]),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def imports(path: Path) -> list[tuple[str, int]]:
    """Every absolute import in the file (function-level ones included), as the module it loads:
    `from a import b` counts as a.b when that is a module, else as a."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: use absolute imports"
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub if sub in MODULES else node.module, node.lineno))
    return out


def layer_of(mod: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or mod.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    assert rank is not None, f"{mod} is in no layer of tests/test_layers.py: place it"
    return rank


GRAPH = {m: sorted({i for i, _ in imports(p) if i in MODULES and i != m}) for m, p in MODULES.items()}


def find_cycle(graph: dict[str, list[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in graph[m]:
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state and (c := visit(n)):
                return c
        state[m] = "done"
        stack.pop()
        return None

    for m in graph:
        if m not in state and (c := visit(m)):
            return c
    return None


def test_no_import_cycles():
    cycle = find_cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_imports_point_down():
    bad = []
    for m, p in MODULES.items():
        for target, line in imports(p):
            if target in MODULES and layer_of(target) > layer_of(m):
                bad.append(f"{p.relative_to(PKG.parent)}:{line}: {m} ({LAYERS[layer_of(m)][0]}) imports "
                           f"{target} ({LAYERS[layer_of(target)][0]})")
    assert not bad, "a lower layer imports a higher one:\n" + "\n".join(bad)


def test_library_does_not_import_the_tools_beside_it():
    bad = [f"{p.relative_to(PKG.parent)}:{line} imports {t}" for m, p in MODULES.items() if not m.startswith(CLI)
           for t, line in imports(p) if t.split(".")[0] in TOOLS]
    assert not bad, "only mwmjax.cli / mwmjax.commands may import data_tools or experiments:\n" + "\n".join(bad)


def test_building_the_command_line_imports_no_jax():
    """`mwm --help` builds every sub-command's parser: it must not pay for importing JAX."""
    code = "import sys; from mwmjax.cli import build_parser; build_parser(); print(sorted(m for m in sys.modules if m == 'jax'))"
    r = subprocess.run([sys.executable, "-c", code], cwd=PKG.parent, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr[-2000:]


def escapes_package(text: str, depth: int) -> list[str]:
    """`Path(__file__)...` expressions in `text` that climb out of mwmjax/ (a wheel install has no
    source tree); depth: folders between mwmjax/ and the file."""
    bad = []
    for m in re.finditer(r"__file__\)(?:\.resolve\(\))?((?:\.parent(?!s))*)(?:\.parents\[(\d+)\])?", text):
        up = m.group(1).count(".parent") + (int(m.group(2)) + 1 if m.group(2) else 0)
        if up - 1 > depth:
            bad.append(m.group(0))
    return bad


def test_library_reads_no_files_outside_the_package():
    bad = [f"{p.relative_to(PKG.parent)}: {e}" for p in MODULES.values()
           for e in escapes_package(p.read_text(), len(p.relative_to(PKG).parts) - 1)]
    assert not bad, "the library reads files outside mwmjax/:\n" + "\n".join(bad)


def test_checker_finds_a_cycle_and_an_upward_import(tmp_path):
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"]}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": ["b"], "b": []}) is None
    assert layer_of("mwmjax.nn") < layer_of("mwmjax.cdit") < layer_of("mwmjax.train.acc") < layer_of("mwmjax.demo")
    assert layer_of("mwmjax.checkpoints.tensors") < layer_of("mwmjax.checkpoints.nwm")
    f = tmp_path / "m.py"
    f.write_text("import os\ndef f():\n    from mwmjax.train import loop\nfrom mwmjax import cdit, not_a_module\n")
    assert sorted(m for m, _ in imports(f)) == ["mwmjax", "mwmjax.cdit", "mwmjax.train.loop", "os"]
    with pytest.raises(AssertionError, match="no layer"):
        layer_of("somewhere.else")
    assert escapes_package('Path(__file__).resolve().parents[1] / "experiments"', 0)
    assert escapes_package('Path(__file__).parent.parent / "x"', 0)
    assert not escapes_package('Path(__file__).parent / "assets"', 0)
    assert not escapes_package('Path(__file__).parents[1] / "configs"', 1)
