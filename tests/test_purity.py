"""The library must stay pure JAX: no Flax, Optax, Equinox, Haiku or PyTorch under mwmjax/."""

import ast
from pathlib import Path

BANNED = {"flax", "optax", "equinox", "haiku", "torch", "torchvision"}
PKG = Path(__file__).resolve().parents[1] / "mwmjax"


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module.split(".")[0], node.lineno
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
            "import_module",
            "__import__",
        ):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                yield node.args[0].value.split(".")[0], node.lineno


def test_no_banned_imports():
    files = sorted(PKG.rglob("*.py"))
    assert files, "mwmjax/ has no modules"
    bad = [f"{p.relative_to(PKG.parent)}:{line} imports {mod}" for p in files for mod, line in _imports(p) if mod in BANNED]
    assert not bad, "mwmjax/ must stay pure JAX:\n" + "\n".join(bad)


def test_guard_detects_banned_import(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("import os\nfrom torch import nn\nimport importlib\nimportlib.import_module('optax')\n")
    assert {m for m, _ in _imports(bad)} & BANNED == {"torch", "optax"}
