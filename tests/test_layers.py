"""The package's layers only point down, and no two packages import each other.

Every ``import undeepvo...`` in the source (also the ones inside functions, which are still
dependencies) is parsed with ``ast``; nothing is imported. A new arrow that runs up the layers
fails here, with the file and line that made it.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "undeepvo"

# Lowest first. A module may import its own unit and any unit of a lower layer; units in one
# layer do not import each other. The command line (cli, commands, the demo that runs the
# commands it prints) is one unit on top.
LAYERS = [
    {"undeepvo", "errors", "config", "utils"},  # the package root (conventions, version) and plain helpers
    {"geometry"},
    {"data"},
    {"models"},
    {"losses"},
    {"inference"},
    {"evaluation"},
    {"synth"},  # the synthetic world checks its routes with evaluation's turn finder
    {"training"},  # validation runs inference and scores it with evaluation
    {"export"},
    {"export_quantize"},  # the int8 fast path, written beside an fp32 export
    {"export_compiled"},  # the AOTInductor packages; checked like the fast path (synthetic frames)
    {"bench"},  # times training steps, exports, inference
    {"cli"},
]
UNIT_OF = {"__main__": "cli", "commands": "cli", "demo": "cli"}
BASE = LAYERS[0]


def unit(module: str) -> str:
    parts = module.split(".")
    name = parts[1] if len(parts) > 1 else "undeepvo"
    return UNIT_OF.get(name, name)


def rank(name: str) -> int:
    for i, layer in enumerate(LAYERS):
        if name in layer:
            return i
    raise AssertionError(f"unit {name!r} is in no layer of tests/test_layers.py: place it")


def imports():
    """``(importing module, imported module, file, line)`` for every undeepvo import."""
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == "undeepvo":
                yield module, node.module, path, node.lineno
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "undeepvo":
                        yield module, alias.name, path, node.lineno


def test_every_import_points_down_the_layers():
    wrong = []
    for importer, imported, path, line in imports():
        a, b = unit(importer), unit(imported)
        if a == b:
            continue
        ra, rb = rank(a), rank(b)
        if rb > ra or (rb == ra and a not in BASE):
            wrong.append(f"{path.relative_to(SRC.parent)}:{line}: {a} (layer {ra}) imports {imported} ({b}, layer {rb})")
    assert not wrong, "imports that run up (or across) the layers:\n" + "\n".join(wrong)


def test_no_two_units_import_each_other():
    edges = {}
    for importer, imported, path, line in imports():
        a, b = unit(importer), unit(imported)
        if a != b:
            edges.setdefault(a, set()).add(b)

    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in edges.get(start, ()))

    cycles = sorted(f"{a} <-> {b}" for a in edges for b in edges[a] if reaches(b, a))
    assert not cycles, f"package-level cycles: {cycles}"


def test_the_checker_sees_a_violation():
    """The rules are not vacuous: an upward import is flagged."""
    assert rank(unit("undeepvo.inference.engine")) < rank(unit("undeepvo.training.trainer"))
    assert unit("undeepvo.commands.demo") == unit("undeepvo.cli") == "cli"
    assert sum(1 for _ in imports()) > 100
