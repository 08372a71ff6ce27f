"""The package's import architecture (DESIGN.md, Layout): no import cycle, imports only downward
through the layers, `control/` imports no backend, and ``import impact_hal`` pulls in no simulator,
torch or zenoh.

The graph is read from the source with `ast`, without importing anything. Module-level imports
count (also those under ``try:`` or a plain ``if``); imports inside functions (the package's lazy
loading) and under ``if TYPE_CHECKING:`` do not, except in the cycle test that reads both (a lazy
import cycle is still two modules that need each other).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from functools import cache
from pathlib import Path

import pytest

PACKAGE = "impact_hal"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE

# The layers, lowest first. A module may import modules of a lower layer and of its own group;
# the groups of one layer are independent of each other (no import between them), so `control`
# and `backends`, peers in one layer, cannot import each other. A module belongs to the group
# with the longest entry that names it or a package above it; the bare package name names only
# the package's own ``__init__``. A module in no group fails `test_every_module_has_a_layer`.
LAYERS: tuple[Mapping[str, tuple[str, ...]], ...] = (
    # The package's exceptions: any module may raise them; and how a command ends on one
    # (one stderr line, exit codes), shared by the CLI, `impact eval` and the graph runner.
    {"errors": ("impact_hal.errors", "impact_hal.console")},
    # Value types and the math under them.
    {"types/geometry": ("impact_hal.types", "impact_hal.geometry")},
    {
        "model/interfaces": (
            "impact_hal.model",
            "impact_hal.interfaces",
            # Typed config: names backends by "module:Class" string, imports them only when asked.
            "impact_hal.config",
            # Scene descriptions every backend builds from.
            "impact_hal.scene",
            # Exception: contact parameters are data that `scene` carries; the module sits in
            # backends/ beside the engines that apply them, and imports no engine.
            "impact_hal.backends.contact_models",
            # The package facade re-exports the config entry points and the errors.
            "impact_hal",
        ),
    },
    {
        "control": ("impact_hal.control",),
        "backends": ("impact_hal.backends",),
        # Operator input devices: drivers, like backends, over `interfaces`.
        "teleop": ("impact_hal.teleop",),
        # The LeRobot v3.0 format: depends only on the value types.
        "dataset": ("impact_hal.dataset",),
        # The ACT model, training and deployment: over the value types, not tied to a backend.
        "learning": ("impact_hal.learning",),
        # The rerun monitor's drawing: over the value types, the model and the scene.
        "monitor": ("impact_hal.monitor",),
    },
    {
        "transport": ("impact_hal.transport",),
        # What runs over the library in one process: tasks (scene + scripted operator + success
        # check, driven through `control`), lockstep recording, the demo and evaluation.
        "tasks": ("impact_hal.tasks",),
        "recording": ("impact_hal.recording",),
        "demo": ("impact_hal.demo",),
        "eval": ("impact_hal.eval",),
        # The conformance suite and the fakes of real devices (which fake the FCI drivers).
        "testing": ("impact_hal.testing",),
    },
    {
        # `impact eval --graph` composes the controller and policy nodes: it sits with them
        # (the runner imports it lazily, only for --graph).
        "nodes": ("impact_hal.nodes", "impact_hal.eval.graph"),
        # The paper's experiment end to end (record, train, evaluate, report) over the library.
        "reproduce": ("impact_hal.reproduce",),
    },
    {"cli": ("impact_hal.cli",)},
)

# Imports allowed against the layers, each with its reason.
EXCEPTIONS: Mapping[tuple[str, str], str] = {
    ("impact_hal.backends.fci.fake", "impact_hal.testing.fakes.robot"): (
        "the fake pylibfranka moved to testing/fakes/; its old name, named in docs/real_robot.md, stays an alias"
    ),
}

HEAVY = frozenset({"mujoco", "pybullet", "torch", "zenoh", "pinocchio", "pylibfranka", "rerun"})


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(body: list[ast.stmt], *, lazy: bool) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements of a module body: module level only, or also inside functions
    when `lazy`; never those under ``if TYPE_CHECKING:``."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
            continue
        if isinstance(node, ast.If):
            blocks = [node.orelse] if _is_type_checking(node) else [node.body, node.orelse]
        elif isinstance(node, ast.Try):
            blocks = [node.body, *(h.body for h in node.handlers), node.orelse, node.finalbody]
        elif isinstance(node, ast.With | ast.ClassDef):  # a class body runs at import time
            blocks = [node.body]
        elif isinstance(node, ast.For | ast.While):
            blocks = [node.body, node.orelse]
        elif lazy and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            blocks = [node.body]
        else:
            continue
        for block in blocks:
            yield from _import_nodes(block, lazy=lazy)


def imports_of(source: str, module: str, *, is_package: bool, known: frozenset[str], lazy: bool = False) -> set[str]:
    """Names of the modules `source` imports: ``from pkg import sub`` counts as importing
    ``pkg.sub`` where that is a module in `known`, else as importing ``pkg``."""
    out: set[str] = set()
    for node in _import_nodes(ast.parse(source).body, lazy=lazy):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
            continue
        if node.level:
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join([*base, node.module] if node.module else base)
        else:
            target = node.module or ""
        subs = {f"{target}.{alias.name}" for alias in node.names} & known
        out.update(subs)
        if len(subs) < len(node.names):
            out.add(target)
    return out


@cache
def _sources() -> dict[str, tuple[str, bool]]:
    return {_module_name(p): (p.read_text(encoding="utf-8"), p.name == "__init__.py") for p in ROOT.rglob("*.py")}


@cache
def import_graph(lazy: bool = False) -> dict[str, frozenset[str]]:
    """Module -> every module it imports (inside the package and outside)."""
    known = frozenset(_sources())
    return {
        mod: frozenset(imports_of(src, mod, is_package=pkg, known=known, lazy=lazy))
        for mod, (src, pkg) in _sources().items()
    }


def internal(graph: Mapping[str, frozenset[str]]) -> dict[str, set[str]]:
    """The graph restricted to the package's own modules."""
    return {m: {t for t in targets if t in graph} for m, targets in graph.items()}


def cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module, or one module importing
    itself (Tarjan), each sorted; sorted by their first module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp: list[str] = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def group_of(module: str) -> tuple[int, str] | None:
    """(layer index, group name) of `module`, by the longest entry of `LAYERS` that names it."""
    best: tuple[int, int, str] | None = None
    for layer, groups in enumerate(LAYERS):
        for name, entries in groups.items():
            for entry in entries:
                hit = module == entry or (entry != PACKAGE and module.startswith(entry + "."))
                if hit and (best is None or len(entry) > best[0]):
                    best = (len(entry), layer, name)
    return None if best is None else (best[1], best[2])


def layer_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """Every import that goes up a layer or across to a peer group of the same layer."""
    bad = []
    for mod, targets in sorted(graph.items()):
        src = group_of(mod)
        for target in sorted(targets):
            dst = group_of(target)
            if src is None or dst is None or dst[1] == src[1] or (mod, target) in EXCEPTIONS:
                continue
            if dst[0] > src[0]:
                bad.append(f"{mod} ({src[1]}) imports {target} ({dst[1]}), a higher layer")
            elif dst[0] == src[0]:
                bad.append(f"{mod} ({src[1]}) imports {target} ({dst[1]}), a peer of the same layer")
    return bad


def closure(graph: Mapping[str, frozenset[str]], start: str) -> set[str]:
    """Every module (inside the package or outside) that importing `start` imports, with each
    package above an internal module (importing ``a.b`` runs ``a/__init__``)."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        parts = mod.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)) if ".".join(parts[:i]) in graph)
        todo.extend(graph.get(mod, ()))
    return seen


# ---------------------------------------------------------------------------- the package


def test_no_import_cycle() -> None:
    found = cycles(internal(import_graph()))
    assert not found, "import cycles (module level): " + "; ".join(" <-> ".join(c) for c in found)


def test_no_import_cycle_through_lazy_imports() -> None:
    found = cycles(internal(import_graph(lazy=True)))
    assert not found, "import cycles (with imports inside functions): " + "; ".join(" <-> ".join(c) for c in found)


def test_every_module_has_a_layer() -> None:
    missing = sorted(m for m in import_graph() if group_of(m) is None)
    assert not missing, f"modules in no layer of LAYERS (place them in tests/test_architecture.py): {missing}"


def test_imports_only_go_down_the_layers() -> None:
    bad = layer_violations(internal(import_graph()))
    assert not bad, "\n".join(bad)


def test_control_imports_no_backend() -> None:
    graph = import_graph()
    for mod in sorted(m for m in graph if m == "impact_hal.control" or m.startswith("impact_hal.control.")):
        reached = closure(graph, mod)
        backends = sorted(m for m in reached if m.startswith("impact_hal.backends"))
        heavy = sorted(m for m in reached if m.split(".")[0] in HEAVY)
        assert not backends and not heavy, f"{mod} imports {backends + heavy}"


def test_importing_the_package_imports_no_simulator_torch_or_zenoh() -> None:
    heavy = sorted(m for m in closure(import_graph(), PACKAGE) if m.split(".")[0] in HEAVY)
    assert not heavy, f"import impact_hal imports {heavy} at module level"


def test_fci_backend_holds_no_fake() -> None:
    """The fakes of real devices live in `impact_hal.testing.fakes`; the FCI package keeps only
    the alias of the fake pylibfranka's old name, which is the very same module."""
    import importlib

    fci = sorted(p.stem for p in (ROOT / "backends" / "fci").glob("*.py"))
    assert [n for n in fci if "fake" in n] == ["fake"]
    new = importlib.import_module("impact_hal.testing.fakes.robot")
    assert importlib.import_module("impact_hal.backends.fci.fake") is new
    assert {"FakeFrankaServer", "Robot", "serve"} <= set(new.__all__)


# ---------------------------------------------------------------------------- the checker itself


def test_walker_reads_module_level_imports_only() -> None:
    src = (
        "import os\n"
        "from typing import TYPE_CHECKING\n"
        "from impact_hal import geometry, errors_alias\n"
        "from .sibling import thing\n"
        "try:\n    import numpy\nexcept ImportError:\n    import fallback\n"
        "if TYPE_CHECKING:\n    import typed_only\nelse:\n    import runtime_only\n"
        "def f():\n    import lazy_one\n"
        "class C:\n    import in_class\n    def m(self):\n        import lazy_two\n"
    )
    known = frozenset({"impact_hal", "impact_hal.geometry", "impact_hal.pkg.sibling"})
    got = imports_of(src, "impact_hal.pkg.mod", is_package=False, known=known)
    assert got == {
        "os",
        "typing",
        "impact_hal.geometry",
        "impact_hal",
        "impact_hal.pkg.sibling",
        "numpy",
        "fallback",
        "runtime_only",
        "in_class",
    }
    lazy = imports_of(src, "impact_hal.pkg.mod", is_package=False, known=known, lazy=True)
    assert lazy - got == {"lazy_one", "lazy_two"}


def test_cycle_detector_finds_cycles() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"a"}, "b": set()}) == [["a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize(
    ("importer", "imported", "why"),
    [
        ("impact_hal.control.impedance", "impact_hal.backends.mock", "peer"),
        ("impact_hal.types", "impact_hal.model", "higher"),
        ("impact_hal.transport.node", "impact_hal.nodes.common", "higher"),
        ("impact_hal.nodes.graph", "impact_hal.cli", "higher"),
    ],
)
def test_layer_check_flags_a_wrong_import(importer: str, imported: str, why: str) -> None:
    (bad,) = layer_violations({importer: {imported}})
    assert why in bad


def test_layer_check_allows_downward_and_same_group_imports() -> None:
    graph = {
        "impact_hal.cli": {"impact_hal.nodes.graph", "impact_hal"},
        "impact_hal.nodes.policy": {"impact_hal.nodes.common", "impact_hal.transport.keys"},
        "impact_hal.scene": {"impact_hal.backends.contact_models"},
    }
    assert layer_violations(graph) == []
    assert group_of("impact_hal.backends.contact_models") == (2, "model/interfaces")
    assert group_of("impact_hal.nowhere") is None
