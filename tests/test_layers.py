"""The layers of bench/ (docs/architecture.md, "The layers"): every module in one, no import
circle, no import from a lower layer into a higher one, and the sizes a reader can hold.

The import graph is read from the source (`ast`), module-level imports and those inside
functions alike, without importing anything. The checker is tested on a hand-made tree, so a
circle or an upward import added by hand is known to fail the tree's own test.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bench.lifecycle.fingerprint import code_files

ROOT = Path(__file__).resolve().parent.parent

#: Bottom to top. A module may import its own layer and the layers below it; `tables` and
#: `serving` stand side by side and import neither each other nor anything above them. The
#: results page (`bench.report`) is of the tables' layer: it reads the tables, never serving.
LAYERS: tuple[tuple[str, int, tuple[str, ...]], ...] = (
    ("models", 0, ("bench.registry", "bench.contract")),
    ("recipe and data core", 1, ("bench", "bench.recipe", "bench.data")),
    ("storage", 2, ("bench.store", "bench.force_model")),
    ("a run", 3, ("bench.lifecycle",)),
    ("tables", 4, ("bench.tables", "bench.report")),
    ("serving", 4, ("bench.serving",)),
    ("commands", 5, ("bench.commands", "bench.cli", "bench.__main__")),
)  # fmt: skip
#: The longest a function or a file of bench/ may be.
MAX_FUNCTION_LINES, MAX_FILE_LINES = 60, 500


def modules(root: Path, package: str = "bench") -> dict[str, Path]:
    """Every module of `package` under `root`: dotted name -> file."""
    found = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of `known` that module `name` imports, anywhere in its source."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    wanted: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            wanted.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(p for p in [*parts, node.module or ""] if p)
            # `from bench.serving import models` imports the module bench.serving.models; the
            # package itself only when a name is not a module of it (the package's __init__
            # runs first either way, which is not an edge: see `import_graph`)
            named = [f"{base}.{alias.name}" for alias in node.names]
            wanted.update(named)
            if not all(n in known for n in named):
                wanted.add(base)
    found = set()
    for target in wanted:
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)
    return found


def import_graph(root: Path, package: str = "bench") -> dict[str, set[str]]:
    known = modules(root, package)
    # Python imports a package's __init__ before any of its modules; that implicit import
    # is not an edge: only what a module names is.
    return {name: imports(name, path, known) for name, path in known.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def layer_of(name: str, layers=LAYERS) -> tuple[str, int] | None:
    """(layer, rank) of module `name`: the layer with the longest prefix that names it."""
    best = None
    for layer, rank, prefixes in layers:
        for prefix in prefixes:
            if name == prefix or name.startswith(prefix + "."):
                if best is None or len(prefix) > best[0]:
                    best = (len(prefix), layer, rank)
    return None if best is None else best[1:]


def violations(graph: dict[str, set[str]], layers=LAYERS) -> list[str]:
    """Every import that goes up a layer, or sideways between two layers of one rank."""
    found = []
    for name, targets in sorted(graph.items()):
        here = layer_of(name, layers)
        for target in sorted(targets):
            there = layer_of(target, layers)
            if here is None or there is None:
                continue  # reported by the test that every module has a layer
            if there[1] > here[1] or (there[1] == here[1] and there[0] != here[0]):
                found.append(f"{name} ({here[0]}) imports {target} ({there[0]})")
    return found


# --------------------------------------------------------------------------- the checker


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return tmp_path


TOY_LAYERS = (("low", 0, ("pkg.low",)), ("high", 1, ("pkg.high",)),
              ("side", 1, ("pkg.side",)))  # fmt: skip


def test_the_checker_finds_a_circle_through_an_import_inside_a_function(tmp_path):
    root = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low/__init__.py": "",
        "pkg/low/a.py": "from pkg.low import b\n",
        "pkg/low/b.py": "def f():\n    from pkg.low.a import thing\n",
        "pkg/low/c.py": "import pkg.low.a\n",
    })  # fmt: skip
    graph = import_graph(root, "pkg")
    assert graph["pkg.low.a"] == {"pkg.low.b"}  # a module of the package, not the package
    assert graph["pkg.low.b"] == {"pkg.low.a"}
    assert circles(graph) == [["pkg.low.a", "pkg.low.b"]]


def test_the_checker_finds_an_upward_and_a_sideways_import_and_nothing_else(tmp_path):
    root = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low/__init__.py": "",
        "pkg/low/base.py": "def f():\n    from ..high import top\n",  # relative, upward
        "pkg/high/__init__.py": "",
        "pkg/high/top.py": "from pkg.low.base import f\nfrom pkg.side import s\n",
        "pkg/side/__init__.py": "",
        "pkg/side/s.py": "from pkg.low import base\n",
    })  # fmt: skip
    graph = import_graph(root, "pkg")
    # `from pkg.side import s` imports the module s of the side layer (its package's
    # __init__ runs first, as for any import of a module: not an edge).
    assert violations(graph, TOY_LAYERS) == [
        "pkg.high.top (high) imports pkg.side.s (side)",
        "pkg.low.base (low) imports pkg.high.top (high)",
    ]
    assert layer_of("pkg.side.s", TOY_LAYERS) == ("side", 1) and layer_of("pkg", TOY_LAYERS) is None


# --------------------------------------------------------------------------- the tree


def test_every_module_of_bench_has_a_layer():
    assert [name for name in modules(ROOT) if layer_of(name) is None] == []


def test_bench_has_no_import_circle():
    assert circles(import_graph(ROOT)) == []


def test_no_module_imports_from_a_higher_layer():
    assert violations(import_graph(ROOT)) == []


def _lines(node: ast.AST) -> int:
    return node.end_lineno - node.lineno + 1


@pytest.mark.parametrize("name", sorted(modules(ROOT)))
def test_no_function_is_over_60_lines(name):
    path = modules(ROOT)[name]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    long = {node.name: _lines(node) for node in ast.walk(tree)
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            and _lines(node) > MAX_FUNCTION_LINES}  # fmt: skip
    assert long == {}


def test_no_file_is_over_500_lines_but_the_fingerprinted_ones():
    """A fingerprinted file (`bench.lifecycle.fingerprint.code_files`) keeps its path and its content:
    splitting it would make every committed result stale (docs/architecture.md, "The
    layers", the edits that wait for the next change of the recipe)."""
    fingerprinted = {ROOT / name for name in code_files()}
    long = {str(path.relative_to(ROOT)): len(path.read_text().splitlines())
            for path in modules(ROOT).values()
            if len(path.read_text().splitlines()) > MAX_FILE_LINES}  # fmt: skip
    assert {name for name in long if ROOT / name not in fingerprinted} == set(), long


def test_bench_help_loads_no_torch():
    probe = (
        "import sys\n"
        "from bench.cli import main\n"
        "for argv in (['--help'], ['run', '--help'], ['table', '--help'], ['predict', '--help']):\n"
        "    assert main(argv) == 0, argv\n"
        "heavy = sorted(m for m in ('torch', 'torchvision', 'mlflow', 'cv2') if m in sys.modules)\n"
        "print('loaded:', heavy)\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "loaded: []"


#: The most modules bench/'s top level may hold besides `__init__` and `__main__`: the
#: rest of the tree lives in the packages of its layers.
MAX_TOP_LEVEL_MODULES = 8


def test_benchs_top_level_holds_at_most_eight_modules():
    top = sorted(p.name for p in (ROOT / "bench").glob("*.py")
                 if p.name not in ("__init__.py", "__main__.py"))  # fmt: skip
    assert len(top) <= MAX_TOP_LEVEL_MODULES, top


def test_no_argument_parser_is_built_outside_the_commands():
    found = []
    for name, path in modules(ROOT).items():
        if name == "bench.cli" or name.startswith("bench.commands"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute) and node.attr in (
                "ArgumentParser", "add_parser", "add_argument", "add_subparsers"
            ):  # fmt: skip
                found.append(f"{name}:{node.lineno} {node.attr}")
    assert found == []
