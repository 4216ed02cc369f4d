"""Who may import whom (docs/ARCHITECTURE.md §1), every rule: read from the source of every module
(static), and by importing the whole drone side with the training side blocked (dynamic)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = {"runtime": "mcop_edge.runtime", "service": "mcop_edge.service", "models": "mcop_edge.models",
         "export": "mcop_edge.export"}
TRAINING = ("torch", "onnx", "onnxslim", "numba", "mcop_edge.models", "mcop_edge.export")

# part → (never imported anywhere in it, not imported at module level)
RULES = {
    "runtime": (TRAINING + ("mcop_edge.service",), ()),
    "service": (("torch", "onnx", "onnxslim", "numba"), ("mcop_edge.models", "mcop_edge.export")),
    "models": (("mcop_edge.service", "mcop_edge.export"), ()),
    "export": (("mcop_edge.service",), ()),
}


def _imports(path: Path, package: str) -> list[tuple[str, bool]]:
    """(absolute module name, at module level) of every import in a file."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body} | {id(n) for s in tree.body if isinstance(s, (ast.If, ast.Try))
                                        for n in ast.walk(s)}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.append((name, id(node) in top))
    return out


def _matches(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_every_import_follows_the_layering_rules():
    broken = []
    for folder, root in PARTS.items():
        never, not_at_top = RULES[folder]
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            package = ".".join([root, *rel.parts[:-1]])
            for name, at_top in _imports(path, package):
                if _matches(name, never) or (at_top and _matches(name, not_at_top)):
                    broken.append(f"{path.relative_to(REPO)} imports {name}" + (" at module level" if at_top else ""))
    assert not broken, "\n".join(broken)


def test_the_rules_catch_what_they_forbid(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import torch\nfrom ..models import train\n\ndef f():\n    from mcop_edge.export import verify\n")
    found = _imports(bad, "mcop_edge.service")
    assert ("torch", True) in found and ("mcop_edge.models", True) in found and ("mcop_edge.export", False) in found


BLOCKED_IMPORTS = """
import importlib, pkgutil, sys
BLOCKED = ("torch", "onnx", "numba", "onnxslim")
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED or name.startswith(("mcop_edge.models", "mcop_edge.export")):
            raise ImportError(f"blocked: {name}")
sys.meta_path.insert(0, Block())
import mcop_edge.runtime, mcop_edge.service
mods = [m.name for pkg in (mcop_edge.runtime, mcop_edge.service)
        for m in pkgutil.iter_modules(pkg.__path__, pkg.__name__ + ".")]
for m in mods:
    importlib.import_module(m)
cli = importlib.import_module("mcop_edge.service.cli")
cli.build_parser().parse_known_args(["serve", "--port", "8102"])
print(len(mods), "modules")
"""


def test_the_drone_side_runs_without_the_training_side():
    r = subprocess.run([sys.executable, "-c", BLOCKED_IMPORTS], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": ""})
    assert r.returncode == 0, r.stdout + r.stderr
    assert int(r.stdout.split()[0]) >= 30
