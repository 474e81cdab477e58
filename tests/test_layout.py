"""The package's layout contract: no import cycles, no upward imports (docs/internals.md)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import telemetry_tools

PKG = Path(telemetry_tools.__file__).parent
# Lower numbers are lower layers; a module may import its own folder and anything lower.
LAYER = {
    "errors": 0, "validation": 0, "quantities": 0, "progress": 0, "fileio": 0, "pagecache": 0, "_version": 0,
    "blas": 0, "serialize": 0,
    "optics": 1,
    "control": 2, "scenarios": 2, "log": 2,
    "sim": 3, "io": 3,
    "playback": 4, "importers": 4,
    "search": 5, "experiments": 5,
    "sinks": 6,
    "api": 7, "__init__": 8, "cli": 8, "__main__": 9,
}


# The upward edges that stay, each for a reason (docs/internals.md lists them too).
ALLOWED = {
    # GridResult.plot(): a notebook's result object draws itself with the figure code
    ("telemetry_tools.search.grid", "telemetry_tools.sinks.figures"),
    # a sweep is the API's grid run per log on a worker: it builds each log's scorer with it
    ("telemetry_tools.search.sweep", "telemetry_tools.api"),
}


def _modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG.parent).with_suffix("").parts
        out[".".join(parts).removesuffix(".__init__")] = f
    return out


def _imports(mods: dict[str, Path]) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """All imports of our own modules, and those at module level (what can form a cycle)."""
    every, top = defaultdict(set), defaultdict(set)
    for name, f in mods.items():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        # imports under ``if TYPE_CHECKING:`` are annotations, not dependencies
        typing_only = {id(n) for node in tree.body if isinstance(node, ast.If)
                       and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        toplevel = set()
        for node in tree.body:
            toplevel.add(node)
            if isinstance(node, (ast.If, ast.Try)):
                toplevel.update(ast.walk(node))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            if id(node) in typing_only:
                continue
            for t in targets:
                if t in mods and t != name:
                    every[name].add(t)
                    if node in toplevel:
                        top[name].add(t)
    return every, top


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_room_has_a_layer():
    rooms = {_room(m) for m in _modules()}
    assert rooms <= set(LAYER), f"add {sorted(rooms - set(LAYER))} to LAYER and docs/internals.md"


def test_no_upward_imports():
    every, _ = _imports(_modules())
    up = sorted((a, b) for a, bs in every.items() for b in bs
                if _room(a) != _room(b) and LAYER[_room(b)] > LAYER[_room(a)]
                and (a, b) not in ALLOWED)
    assert up == [], f"imports that point up the data flow: {up}"


def test_no_module_level_import_cycles():
    _, top = _imports(_modules())
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str) -> None:
        state[v] = 1
        stack.append(v)
        for w in sorted(top[v]):
            if state.get(w) == 1:
                raise AssertionError(f"import cycle: {' -> '.join(stack[stack.index(w):] + [w])}")
            if w not in state:
                visit(w)
        stack.pop()
        state[v] = 2

    for v in sorted(_modules()):
        if v not in state:
            visit(v)
