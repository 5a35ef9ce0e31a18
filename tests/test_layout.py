"""The package layering of ARCHITECTURE.md, checked on the source.

Every ``import`` in dam_live (module level and inside functions alike) is
read with :mod:`ast`; a module may import its own room and the rooms below
it, never one above. The evaluator core imports no I/O (no sockets, event
loops, threads, subprocesses or clocks), the wire codecs no sockets, and the
module-level imports have no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dam_live"

#: Room -> layer. A room imports rooms of a lower layer (and itself) only.
LAYERS = {
    "__init__": 0,  # the package root: __version__ and a docstring, imports nothing
    "errors": 0,
    "phonemes": 1, "events": 1,
    # the evaluator core: the model file, the kernels and the rig mapping;
    # the event policy on top; then the offline and streaming evaluators
    # and the NumPy oracle, which do not import one another
    "model": 2, "kernels": 2, "retarget": 2,
    "timeline": 2.1,
    "synth": 2.2, "stream": 2.2, "reference": 2.2,
    # files and wire formats
    "io": 3, "wire": 3,
    # phoneme sources
    "sources": 4,
    # fitting and evaluation
    "train": 5,
    # front ends and the real-time server (peers: none imports another)
    "video": 6, "preview": 6, "live": 6,
    "bench": 7,
    "cli": 8,
    "__main__": 9,
}  # fmt: skip
CORE = {room for room, layer in LAYERS.items() if 1 <= layer < 3}
#: What the core never imports: it is sans-I/O (time is an argument).
NO_IO = {"socket", "asyncio", "websockets", "threading", "subprocess", "selectors", "time", "pythonosc"}
#: What the wire codecs never import: they turn values into bytes and back.
NO_SOCKETS = {"socket", "asyncio", "websockets", "selectors", "pythonosc"}


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


MODULES = _modules()


def _imports(name: str, path: Path, *, top_level_only: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the module."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if node.module is None or node.level and not node.module:
                # "from . import x": x may be a module of the package
                found += [(node.lineno, f"{target}.{alias.name}" if f"{target}.{alias.name}" in MODULES else target)
                          for alias in node.names]
            else:
                found.append((node.lineno, target))
    return found


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_room_has_a_layer():
    rooms = {_room(name) for name in MODULES} - {"models", "shaders"}
    assert rooms <= set(LAYERS), f"rooms without a layer in LAYERS (add them, and to ARCHITECTURE.md): {rooms - set(LAYERS)}"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_go_down_the_layers(name):
    room = _room(name)
    if room in ("models", "shaders"):
        return
    wrong = []
    for line, target in _imports(name, MODULES[name]):
        top = target.split(".")[0]
        if top == "dam_live":
            other = _room(target)
            if other in ("models", "shaders"):
                continue
            if other != room and other != "__init__" and LAYERS[other] >= LAYERS[room]:
                wrong.append(f"line {line}: {target} ({other}, layer {LAYERS[other]} >= {room}'s {LAYERS[room]})")
        elif room in CORE and top in NO_IO:
            wrong.append(f"line {line}: {target} (the core does no I/O)")
        elif room == "wire" and top in NO_SOCKETS:
            wrong.append(f"line {line}: {target} (wire codecs move no bytes)")
    assert not wrong, f"{name} imports above its layer:\n" + "\n".join(wrong)


def test_module_level_imports_have_no_cycle():
    graph = {name: {t for _, t in _imports(name, path, top_level_only=True) if t in MODULES and t != name}
             for name, path in MODULES.items()}
    # A package's __init__ importing its own submodules is fine; drop those edges
    # when the submodule imports the package only for a sibling.
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)
