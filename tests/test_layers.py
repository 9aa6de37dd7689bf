"""Layers point down: every import inside mwmjax/ (at module level, inside a function, or
`importlib.import_module` / `__import__` of a literal name) goes to a module of the same or a
lower layer, the import graph has no cycle, and the library never imports the tools beside the
package (data_tools/, experiments/) — only the command line may. No module is longer than
MAX_LINES, and no module uses another's private (`_x`) names.

docs/design.md's layer table is rendered from LAYERS: `python tests/test_layers.py` rewrites it."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "mwmjax"
DESIGN = PKG.parent / "docs" / "design.md"
TOOLS = {"data_tools", "experiments"}
CLI = ("mwmjax.cli", "mwmjax.commands")
ROOT = "mwmjax"
MAX_LINES = 600
# Modules over MAX_LINES while they are being split; each entry must be over it (so the list
# cannot outlive the split), and the list ends empty.
TOO_LONG_UNTIL_SPLIT: set[str] = set()
# (module, private name of another module it uses) while a split is under way; each entry must
# still occur, and the list ends empty.
PRIVATE_UNTIL_SPLIT: set[tuple[str, str]] = set()

# Lowest first. A module is placed by its longest matching prefix; the package root places only
# itself, so every other module must be listed.
LAYERS = [
    ("foundations", ["mwmjax", "mwmjax.errors", "mwmjax.config", "mwmjax.files", "mwmjax.cache", "mwmjax.shipped",
                     "mwmjax.dataset_spec", "mwmjax.geometry", "mwmjax.stats", "mwmjax.compilation",
                     "mwmjax.distributed"]),
    ("maths, data and the world", ["mwmjax.nn", "mwmjax.diffusion", "mwmjax.optim", "mwmjax.data",
                                   "mwmjax.checkpoints.torch_format", "mwmjax.checkpoints.torch_storage",
                                   "mwmjax.checkpoints.unpickling", "mwmjax.checkpoints.torch_load",
                                   "mwmjax.checkpoints.torch_save", "mwmjax.checkpoints.tensors",
                                   "mwmjax.checkpoints.numpy_pickle", "mwmjax.sim"]),
    ("models", ["mwmjax.cdit", "mwmjax.vae", "mwmjax.lpips", "mwmjax.tokenizer", "mwmjax.lora", "mwmjax.model",
                "mwmjax.checkpoints"]),
    ("training, planning, evaluation", ["mwmjax.train", "mwmjax.planning", "mwmjax.evaluate", "mwmjax.metrics", "mwmjax.inception",
                                        "mwmjax.weights"]),
    ("programs", ["mwmjax.demo", "mwmjax.serve", "mwmjax.export"]),
    ("command line", ["mwmjax.cli", "mwmjax.commands"]),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def dynamic_import(node: ast.AST) -> str | None:
    """The module named by `importlib.import_module("m")`, `import_module("m")` or `__import__("m")`."""
    if not isinstance(node, ast.Call) or not node.args:
        return None
    f, arg = node.func, node.args[0]
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
    if name in ("import_module", "__import__") and isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    return None


def imports(path: Path) -> list[tuple[str, int]]:
    """Every absolute import in the file (function-level and literal dynamic ones included), as the
    module it loads: `from a import b` counts as a.b when that is a module, else as a."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: use absolute imports"
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub if sub in MODULES else node.module, node.lineno))
        elif (name := dynamic_import(node)) is not None:
            out.append((name, node.lineno))
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_uses(path: Path) -> list[tuple[str, int]]:
    """Another module's private names the file uses, as "module._name": imported
    (`from m import _x`) or read off an imported module (`from pkg import m; m._x`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out, bound = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == ROOT:
            for a in node.names:
                if _private(a.name):
                    out.append((f"{node.module}.{a.name}", node.lineno))
                elif f"{node.module}.{a.name}" in MODULES:
                    bound[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            bound.update({a.asname: a.name for a in node.names if a.asname and a.name.split(".")[0] == ROOT})
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound \
                and _private(node.attr):
            out.append((f"{bound[node.value.id]}.{node.attr}", node.lineno))
    return out


def layer_of(mod: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or (mod.startswith(p + ".") and p != ROOT)) and len(p) > best:
                best, rank = len(p), i
    assert rank is not None, f"{mod} is in no layer of tests/test_layers.py: place it"
    return rank


def size_problems(paths: dict[str, int], allowed: set[str], limit: int = MAX_LINES) -> list[str]:
    """paths: {file: line count} -> a complaint for each file over `limit` and not `allowed`, and
    for each `allowed` file that is not over it."""
    bad = [f"{f}: {n} lines, more than {limit}; split it by job" for f, n in paths.items() if n > limit and f not in allowed]
    return bad + [f"{f} is listed in TOO_LONG_UNTIL_SPLIT but "
                  + (f"has {paths[f]} lines" if f in paths else "no longer exists") + ": take it off the list"
                  for f in sorted(allowed) if paths.get(f, 0) <= limit]


def render_layers() -> str:
    """LAYERS as the markdown table in docs/design.md, the top layer first."""
    def name(p):
        return "the package root" if p == ROOT else f"`{p.removeprefix(ROOT + '.')}`"

    rows = [f"| {layer} | {', '.join(name(p) for p in prefixes)} |" for layer, prefixes in reversed(LAYERS)]
    return "\n".join(["| layer | modules (a package includes its submodules) |", "|---|---|", *rows])


BEGIN = "<!-- layers: rendered from LAYERS in tests/test_layers.py by `python tests/test_layers.py` -->"
END = "<!-- /layers -->"


def with_layers(text: str) -> str:
    """text (docs/design.md) with the block between BEGIN and END replaced by `render_layers()`."""
    head, sep, rest = text.partition(BEGIN + "\n")
    assert sep and END in rest, f"{DESIGN} lacks the {BEGIN} ... {END} block"
    return f"{head}{BEGIN}\n{render_layers()}\n{END}{rest.partition(END)[2]}"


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


def test_no_module_is_too_long():
    lengths = {p.relative_to(PKG.parent).as_posix(): len(p.read_text().splitlines()) for p in MODULES.values()}
    bad = size_problems(lengths, TOO_LONG_UNTIL_SPLIT)
    assert not bad, "\n".join(bad)


def test_no_module_uses_another_modules_private_names():
    found = {(m, target): f"{p.relative_to(PKG.parent)}:{line}" for m, p in MODULES.items()
             for target, line in private_uses(p)}
    bad = [f"{where}: {m} uses {t}; make it public (named once, documented) or keep it in its module"
           for (m, t), where in found.items() if (m, t) not in PRIVATE_UNTIL_SPLIT]
    bad += [f"{m} no longer uses {t}: take it off PRIVATE_UNTIL_SPLIT" for m, t in sorted(PRIVATE_UNTIL_SPLIT - set(found))]
    assert not bad, "\n".join(bad)


def test_design_doc_draws_the_layers_of_this_test():
    text = DESIGN.read_text()
    assert with_layers(text) == text, f"{DESIGN}'s layer table differs from LAYERS: run `python tests/test_layers.py`"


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


def test_checker_finds_long_modules_private_uses_and_dynamic_imports(tmp_path):
    assert size_problems({"a.py": 601, "b.py": 600}, set()) == ["a.py: 601 lines, more than 600; split it by job"]
    assert size_problems({"a.py": 601}, {"a.py"}) == []
    assert "has 12 lines: take it off the list" in size_problems({"a.py": 12}, {"a.py"})[0]
    assert "no longer exists" in size_problems({}, {"a.py"})[0]
    f = tmp_path / "m.py"
    f.write_text("from mwmjax.planning.cem import _cem_core, CEMConfig\nfrom mwmjax.planning import __doc__, cem as P\n"
                 "import mwmjax.cdit as C\nP._cem_jit(C._self_attention, P.__doc__, P.cem_plan)\nimport os\nos._exit\n")
    assert sorted(private_uses(f)) == [("mwmjax.cdit._self_attention", 4), ("mwmjax.planning.cem._cem_core", 1),
                                       ("mwmjax.planning.cem._cem_jit", 4)]
    f.write_text("import importlib\nimportlib.import_module('mwmjax.serve')\n__import__('data_tools.ingest')\n"
                 "name = 'x'\nimportlib.import_module(name)\n")
    assert sorted(imports(f)) == [("data_tools.ingest", 3), ("importlib", 1), ("mwmjax.serve", 2)]
    assert layer_of("mwmjax") == 0
    with pytest.raises(AssertionError, match="no layer"):
        layer_of("mwmjax.not_placed")
    doc = f"intro\n{BEGIN}\nstale\n{END}\nrest\n"
    assert with_layers(doc) == f"intro\n{BEGIN}\n{render_layers()}\n{END}\nrest\n"
    assert with_layers(with_layers(doc)) == with_layers(doc)
    assert render_layers().splitlines()[2].startswith("| command line |")


if __name__ == "__main__":
    DESIGN.write_text(with_layers(DESIGN.read_text()))
