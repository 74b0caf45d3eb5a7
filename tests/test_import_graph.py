"""The packages' import graph: no circles (imports inside functions count too), and the deployment
package (runtime/) never imports the synthetic worlds, training or export."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: nightloc's packages and their folders (pyproject's package-dir)
PACKAGES = {
    "nightloc": "nightloc",
    "nightloc.runtime": "runtime",
    "nightloc.train": "train",
    "nightloc.export": "export",
    "nightloc.synth": "synth",
}


def _modules() -> dict[str, Path]:
    """Every module of every package: dotted name -> file."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for f in sorted((ROOT / folder).rglob("*.py")):
            parts = list(f.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the nightloc modules it imports anywhere in its body (relative imports resolved)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, f in mods.items():
        is_pkg = f.name == "__init__.py"
        here = name.split(".") if is_pkg else name.split(".")[:-1]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here[: len(here) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                # ``from pkg import mod`` names a module; ``from mod import obj`` the module itself
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                continue
            deps.update(t for t in targets if t in mods and t != name)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]], prefix: str) -> list[list[str]]:
    """Import circles among the modules whose names start with ``prefix`` (one per circle found)."""
    nodes = {n for n in graph if n.startswith(prefix)}
    found, state = [], dict.fromkeys(nodes, 0)  # 0 new, 1 on the stack, 2 done

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n] & nodes):
            if state[d] == 1:
                found.append(stack[stack.index(d) :] + [d])
            elif state[d] == 0:
                visit(d, stack)
        stack.pop()
        state[n] = 2

    for n in sorted(nodes):
        if state[n] == 0:
            visit(n, [])
    return found


def test_the_checker_finds_a_circle():
    graph = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "b.w": {"a.x"}}
    assert cycles(graph, "a.") == [["a.x", "a.y", "a.z", "a.x"]]
    assert cycles(graph, "b.") == []


def test_graph_sees_imports_inside_functions():
    graph = import_graph()
    # export/cli.py imports onnx_export inside its command (torch loads only when it runs)
    assert "nightloc.export.onnx_export" in graph["nightloc.export.cli"]
    assert "nightloc.synth.world" in graph["nightloc.synth.aachen"]


@pytest.mark.parametrize(
    "package", ["nightloc.runtime", "nightloc.train", "nightloc.export", "nightloc.synth"]
)
def test_no_import_circle(package):
    assert cycles(import_graph(), package + ".") == []


def test_runtime_imports_no_synth_train_or_export():
    graph = import_graph()
    bad = {
        (m, d)
        for m, deps in graph.items()
        if m.startswith("nightloc.runtime")
        for d in deps
        if not d.startswith("nightloc.runtime")
    }
    assert bad == set()
    assert not (ROOT / "runtime" / "synth.py").exists()


#: runtime/'s rooms, bottom up, and the rooms each may import (besides itself). The data model
#: (core) and the readers never reach localization or sequences; sequences see no index at all
#: (they work on the Localizer's answers and the database records), and only cli/ sees every room.
ROOMS: dict[str, set[str]] = {
    "core": set(),
    "imaging": {"core"},
    "readers": {"core", "imaging"},
    "describe": {"core", "imaging"},
    "formats": {"core", "imaging", "readers"},
    "evaluation": {"core", "readers"},
    "index": {"core", "imaging", "readers", "describe"},
    "sequence": {"core", "readers"},
    "localize": {"core", "imaging", "readers", "describe", "formats", "index", "sequence"},
    "cli": {
        "core",
        "imaging",
        "readers",
        "describe",
        "formats",
        "evaluation",
        "index",
        "sequence",
        "localize",
    },
}
#: the index's interface (what other rooms may import from index/); backends load by name
INDEX_INTERFACE = {"nightloc.runtime.index", "nightloc.runtime.index.base", "nightloc.runtime.index.store"}


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[:2] == ["nightloc", "runtime"] else None


def test_runtime_is_rooms_with_a_docstring_each():
    top = sorted(f.name for f in (ROOT / "runtime").glob("*.py"))
    rooms = sorted(d.name for d in (ROOT / "runtime").iterdir() if (d / "__init__.py").is_file())
    assert len(top) <= 16, top
    assert rooms == sorted(ROOMS), rooms
    for room in rooms:
        doc = ast.get_docstring(ast.parse((ROOT / "runtime" / room / "__init__.py").read_text()))
        assert doc and len(doc.splitlines()[0]) > 20, f"runtime/{room}/__init__.py needs a one-line docstring"


def test_rooms_import_only_the_rooms_below_them():
    bad = sorted(
        (m, d)
        for m, deps in import_graph().items()
        if _room(m) is not None
        for d in deps
        if _room(d) not in (None, _room(m)) and _room(d) not in ROOMS[_room(m)]
    )
    assert bad == []


def test_the_room_layering_has_no_circle():
    graph = {room: {f"{d}" for d in deps} for room, deps in ROOMS.items()}
    assert cycles({f"r.{k}": {f"r.{d}" for d in v} for k, v in graph.items()}, "r.") == []


def test_other_rooms_see_only_the_index_interface():
    bad = sorted(
        (m, d)
        for m, deps in import_graph().items()
        if _room(m) not in (None, "index", "cli")
        for d in deps
        if _room(d) == "index" and d not in INDEX_INTERFACE
    )
    assert bad == []


def test_the_layering_check_sees_a_wrong_import():
    graph = import_graph()
    graph["nightloc.runtime.readers.folder"] = {"nightloc.runtime.sequence.hmm"}
    wrong = [
        (m, d)
        for m, deps in graph.items()
        if _room(m) == "readers"
        for d in deps
        if _room(d) not in (None, "readers") and _room(d) not in ROOMS["readers"]
    ]
    assert wrong == [("nightloc.runtime.readers.folder", "nightloc.runtime.sequence.hmm")]


#: what benchmarks/ may import from the runtime besides the rooms' interfaces (their
#: ``__init__``): the index backends' plug-in modules and the click commands
BENCHMARK_EXTRAS = (
    "nightloc.runtime.index.hnsw",
    "nightloc.runtime.index.faiss_ivf",
    "nightloc.runtime.index.faiss_plan",
    "nightloc.runtime.cli.",
)


def _benchmark_runtime_imports() -> list[tuple[str, str]]:
    """(file, module) of every nightloc.runtime import in benchmarks/."""
    out = []
    for f in sorted((ROOT / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom) and not node.level and node.module:
                mods = [node.module]
                if node.module in ("nightloc.runtime", *(f"nightloc.runtime.{r}" for r in ROOMS)):
                    mods = [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            else:
                continue
            out += [(f.name, m) for m in mods if m.startswith("nightloc.runtime")]
    return out


def test_benchmarks_import_only_the_api_and_the_rooms_interfaces():
    modules = _modules()
    bad = [
        (f, m)
        for f, m in _benchmark_runtime_imports()
        # a name from a room's __init__ is fine; a module below a room is not
        if m in modules and m.count(".") > 2 and not m.startswith(BENCHMARK_EXTRAS)
    ]
    assert bad == []
    assert any(m.startswith("nightloc.runtime.sequence") for _, m in _benchmark_runtime_imports())


def _signatures() -> list[tuple[str, str, int, bool]]:
    """(file, function, parameter count without self/cls, is a click command) of runtime/."""
    out = []
    for f in sorted((ROOT / "runtime").rglob("*.py")):
        for n in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = n.args
                count = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                count += (a.vararg is not None) + (a.kwarg is not None)
                count -= bool(a.args) and a.args[0].arg in ("self", "cls")
                click = any("click." in ast.unparse(d) for d in n.decorator_list)
                out.append((str(f.relative_to(ROOT)), n.name, count, click))
    return out


def test_runtime_functions_take_at_most_12_parameters_and_modules_stay_short():
    long_signatures = [(f, fn, c) for f, fn, c, click in _signatures() if c > 12 and not click]
    assert long_signatures == []
    assert any(c > 12 for _, _, c, click in _signatures() if click)  # the check sees the click commands
    long_modules = [
        (str(f.relative_to(ROOT)), n)
        for f in sorted((ROOT / "runtime").rglob("*.py"))
        if (n := len(f.read_text().splitlines())) > 600
    ]
    assert long_modules == []
