"""The import graph of src/saaf (read with ast, nothing imported): no import runs up the layers of
docs/DESIGN.md §1 and no two modules import each other, directly or around a circle, lazy imports included.

Every module is what its package is: a stage's ``cli.py`` (``saaf.autoencoder.cli``, ``saaf.scene.cli``)
is in its stage's layer and builds its commands with the command kit at the ground floor
(``saaf.cli_kit``), never with the app layer.
"""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx
import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "saaf"

# Lowest first; a module may import its own layer and the layers before it.
LAYERS = (
    # the ground floor: a module here imports no other layer (the command kit included)
    (
        "saaf",
        "saaf.errors",
        "saaf.io",
        "saaf.arrays",
        "saaf.registry",
        "saaf.threads",
        "saaf.hub",
        "saaf.cli_kit",
    ),  # fmt: skip
    ("saaf.scene",),
    ("saaf.pipeline",),
    ("saaf.splat",),
    ("saaf.tracks",),
    ("saaf.labels",),
    ("saaf.features",),
    ("saaf.autoencoder",),
    ("saaf.calibration",),
    ("saaf.field",),
    ("saaf.query",),
    ("saaf.eval",),
    ("saaf.app",),
)

# Edges that close a circle or run up the layers in code another change owns, left to it: each is
# reported by test_known_edges_are_gone (xfail) until it is removed, and skipped by the tests above.
KNOWN: set[tuple[str, str]] = set()


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer(module: str) -> int:
    """The layer index of a saaf module: that of the longest prefix in LAYERS."""
    best = -1
    for k, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if module == p or (p != "saaf" and module.startswith(p + ".")):
                best = k
    if best < 0:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS and to docs/DESIGN.md §1")
    return best


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(SRC.rglob("*.py"))}


def resolve(name: str, known: dict[str, Path]) -> str | None:
    """The saaf module an imported name lives in (``saaf.x.y.Name`` -> ``saaf.x.y``)."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def imports() -> list[tuple[str, str, str]]:
    """(importer, imported module, file:line) for every saaf import in src/saaf, lazy ones included."""
    known = modules()
    out = []
    for mod, path in known.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names]
            for n in names:
                if not n.startswith("saaf"):
                    continue
                target = resolve(n, known)
                if target and target != mod:
                    out.append((mod, target, f"{path.relative_to(SRC.parents[1])}:{node.lineno}"))
    return out


def upward() -> list[tuple[str, str, str]]:
    return [(a, b, where) for a, b, where in imports() if layer(b) > layer(a)]


def test_every_module_has_a_layer() -> None:
    for mod in modules():
        layer(mod)


def test_no_import_runs_up_the_layers() -> None:
    bad = [f"{where}: {a} imports {b}" for a, b, where in upward() if (a, b) not in KNOWN]
    assert not bad, "imports up the layers (docs/DESIGN.md §1):\n" + "\n".join(bad)


def test_no_import_circles_between_modules() -> None:
    g = nx.DiGraph()
    for a, b, where in imports():
        # A package's __init__ re-exports its modules: the edge package -> its own module is no circle.
        if not b.startswith(a + ".") and (a, b) not in KNOWN:
            g.add_edge(a, b, where=where)
    cycles = list(nx.simple_cycles(g))
    assert not cycles, "import circles:\n" + "\n".join(
        " -> ".join(f"{c[i]} ({g.edges[c[i], c[(i + 1) % len(c)]]['where']})" for i in range(len(c)))
        for c in cycles[:10]
    )


@pytest.mark.xfail(reason="edges owned by other changes (KNOWN); remove them from KNOWN once they are gone")
@pytest.mark.skipif(not KNOWN, reason="no known edge left")
def test_known_edges_are_gone() -> None:
    present = {(a, b) for a, b, _ in imports()}
    assert not KNOWN & present, sorted(KNOWN & present)


def test_the_check_finds_an_upward_import(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The test above can fail: a scene module importing the query package is reported."""
    fake = tmp_path / "saaf"
    for p in SRC.rglob("*.py"):
        q = fake / p.relative_to(SRC)
        q.parent.mkdir(parents=True, exist_ok=True)
        q.write_text(p.read_text())
    (fake / "scene" / "oops.py").write_text("from saaf.query.field import LanguageField\n")
    monkeypatch.setattr(__import__(__name__), "SRC", fake)
    assert ("saaf.scene.oops", "saaf.query.field") in {(a, b) for a, b, _ in upward()}
