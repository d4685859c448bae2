"""The code fingerprint of a run: a hash of exactly the code that can change its result.

Covered: the recipe (`bench.recipe.train`), precision and memory format (`bench.recipe.runtime`), the
measuring path (`bench.recipe.timing`, whose figures a run logs), the metrics, the model's own module
and, transitively, every module of the project that any of these imports, found by reading
their `import` statements (module level and inside functions) without importing anything.
A model defined outside this repository (a plug-in package or a single file) is covered the
same way: its file and the modules of its own package that it imports.

What is hashed is the code alone (`normalised_source`), independent of where it lies and of
the words it says (docs/architecture.md, "The code fingerprint"):

- each covered file's syntax tree, without docstrings, comments or formatting;
- without the project's module paths: an import of a project module names neither its
  package nor its file (`from bench.recipe.config import X` and `from bench.recipe.config import X`
  read alike), nor does a string that is a project module's dotted name;
- without message text: the arguments of a raised exception, of `print`, of a warning or a
  logging call, the `help=` / `description=` / `epilog=` / `message=` / `msg=` of any call,
  what is assigned to a variable `message` or `msg`, and a `"__doc__"` entry of a dict (the
  docstring of a class made by a call);
- without the settings' values: the `profiles=` and `default=` of a `Setting(...)`
  declaration read as `<value>`; a run's value of each setting is hashed as part of its
  configuration instead, so choosing a profile's budget stales only that profile's runs;
- neither the files' paths nor their order: the hash is over the sorted normalised trees, and
  a file with no code left (a package's docstring-only `__init__`) adds nothing.

So moving a module (and updating the imports that name it), splitting the text of a message,
rewording a help text or changing a profile's value of a setting keeps the fingerprint; a
changed number, name, operator, argument default or statement moves it.

Left out, so that editing them never invalidates a run: orchestration and presentation (the
harness, tracking, tables, figures, the CLI) and the synthetic-data generator, whose output
reaches the run hash through the dataset's content hash instead (docs/architecture.md,
"The run cache").
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import sys
from pathlib import Path

#: Where the fingerprint starts; everything of the project they import follows.
RECIPE_MODULES = (
    "bench.recipe.train",
    "bench.recipe.runtime",
    "bench.recipe.timing",
    "bench.recipe.evaluate",
)
#: Never followed, nor their submodules: their effect on a run is hashed another way (the
#: dataset content hash).
NOT_FOLLOWED = frozenset({"bench.data.synth"})
#: Top-level packages of this project.
PROJECT_PACKAGES = ("bench", "tdl", "baselines")

PROJECT_ROOT = Path(__file__).resolve().parents[2]


def _module_file(name: str, root: Path) -> Path | None:
    """The source file of module `name` under `root` (package `__init__.py` or module file)."""
    base = root.joinpath(*name.split("."))
    for candidate in (base / "__init__.py", base.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None


@functools.lru_cache(maxsize=1024)
def _parsed(source: bytes, filename: str) -> tuple[tuple, str]:
    """What the fingerprint reads of a file's bytes: its imports, as (level, module, names)
    with level -1 for a plain `import`, and its normalised syntax tree ("" for a file with
    no code). Keyed by the bytes themselves, so a process that fingerprints many runs parses
    each file once and an edited file is parsed again."""
    tree = ast.parse(source, filename=filename)
    imports = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.append((-1, "", tuple(alias.name for alias in node.names)))
        elif isinstance(node, ast.ImportFrom):
            imports.append((node.level, node.module or "", tuple(a.name for a in node.names)))
    tree = _sorted_imports(_CodeOnly().visit(_without_docstrings(tree)))
    if all(isinstance(node, ast.Pass) for node in tree.body):
        return tuple(imports), ""
    return tuple(imports), ast.dump(tree, annotate_fields=False, include_attributes=False)


#: What a project module's path becomes in the normalised tree.
_PROJECT = "<project>"
#: What message text becomes.
_MESSAGE = "<message>"
#: Keyword arguments whose value is text for a reader, whatever the call.
_TEXT_KEYWORDS = frozenset({"help", "description", "epilog", "message", "msg"})
#: Variables that hold text for a reader: what is assigned to them is message text.
_TEXT_NAMES = frozenset({"message", "msg"})
#: Calls whose positional arguments are text for a reader: `print`, warnings and logging.
_TEXT_CALLS = frozenset({"print", "warn", "debug", "info", "warning", "error", "exception",
                         "critical"})  # fmt: skip
#: What a setting's value becomes.
_VALUE = "<value>"
#: The keywords of a `Setting(...)` declaration (`bench.recipe.config.SETTINGS`) that hold
#: values, not code: a profile's value and the default. Every run setting is a field of the
#: configuration hash, so a run's value of it is hashed as the run's own; a value changed in
#: one profile then makes stale the runs whose value changed, not every run of every profile.
_VALUE_KEYWORDS = frozenset({"profiles", "default"})


def _is_project_path(name: str | None) -> bool:
    parts = (name or "").split(".")
    return parts[0] in PROJECT_PACKAGES and all(p.isidentifier() for p in parts)


class _Text(ast.NodeTransformer):
    """Every string and f-string of a tree as `_MESSAGE`."""

    def visit_JoinedStr(self, node: ast.JoinedStr) -> ast.AST:
        return ast.Constant(_MESSAGE)

    def visit_Constant(self, node: ast.Constant) -> ast.AST:
        return ast.Constant(_MESSAGE) if isinstance(node.value, str) else node


def _as_message(node: ast.AST) -> ast.AST:
    """`node` with every string and f-string in it replaced by `_MESSAGE`."""
    return _Text().visit(node)


def _sorted_imports(tree: ast.AST) -> ast.AST:
    """`tree` with every run of consecutive imports as one import per name, sorted: the
    order and grouping an import sorter gives them follow the modules' paths, which a move
    changes."""
    for node in ast.walk(tree):
        for field in ("body", "orelse", "finalbody"):
            body = getattr(node, field, None)
            if isinstance(body, list) and any(isinstance(s, ast.Import | ast.ImportFrom)
                                              for s in body):  # fmt: skip
                setattr(node, field, _sorted_runs(body))
    return tree


def _sorted_runs(body: list) -> list:
    out: list = []
    run: list = []
    for statement in [*body, None]:
        if isinstance(statement, ast.Import | ast.ImportFrom):
            run += [_one(statement, alias) for alias in statement.names]
            continue
        out += sorted(run, key=ast.dump)
        run = []
        if statement is not None:
            out.append(statement)
    return out


def _one(statement: ast.Import | ast.ImportFrom, alias: ast.alias) -> ast.stmt:
    if isinstance(statement, ast.Import):
        return ast.Import([alias])
    return ast.ImportFrom(statement.module, [alias], statement.level)


class _CodeOnly(ast.NodeTransformer):
    """The tree without the project's module paths and without message text (the module's
    docstring says which)."""

    def visit_Import(self, node: ast.Import) -> ast.AST:
        for alias in node.names:
            if _is_project_path(alias.name):
                alias.name = _PROJECT
        return node

    def visit_ImportFrom(self, node: ast.ImportFrom) -> ast.AST:
        if node.level or _is_project_path(node.module):
            node.module, node.level = _PROJECT, 0
        return node

    def visit_Constant(self, node: ast.Constant) -> ast.AST:
        if isinstance(node.value, str) and "." in node.value and _is_project_path(node.value):
            return ast.Constant(_PROJECT)
        return node

    def visit_Assign(self, node: ast.Assign) -> ast.AST:
        self.generic_visit(node)
        if all(isinstance(t, ast.Name) and t.id in _TEXT_NAMES for t in node.targets):
            node.value = _as_message(node.value)
        return node

    def visit_Dict(self, node: ast.Dict) -> ast.AST:
        self.generic_visit(node)  # a class made by a call: its "__doc__" is a docstring
        node.values = [_as_message(v) if isinstance(k, ast.Constant) and k.value == "__doc__"
                       else v for k, v in zip(node.keys, node.values)]  # fmt: skip
        return node

    def visit_Raise(self, node: ast.Raise) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.exc, ast.Call):
            node.exc.args = [_as_message(arg) for arg in node.exc.args]
            node.exc.keywords = [ast.keyword(k.arg, _as_message(k.value))
                                 for k in node.exc.keywords]  # fmt: skip
        return node

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        func = node.func
        name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
        if name in _TEXT_CALLS:
            node.args = [_as_message(arg) for arg in node.args]
        node.keywords = [ast.keyword(k.arg, _as_message(k.value)) if k.arg in _TEXT_KEYWORDS
                         else k for k in node.keywords]  # fmt: skip
        if name == "Setting":
            node.keywords = [ast.keyword(k.arg, ast.Constant(_VALUE)) if k.arg in _VALUE_KEYWORDS
                             else k for k in node.keywords]  # fmt: skip
        return node


def _imported_names(path: Path, module: str) -> set[str]:
    """Every module name an `import` in `path` may refer to (absolute, relative resolved)."""
    imports, _ = _parsed(path.read_bytes(), str(path))
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for level, module_name, aliases in imports:
        if level < 0:
            names.update(aliases)
            continue
        if level:
            parts = package.split(".")
            base_parts = parts[: len(parts) - level + 1] if level > 1 else parts
            base = ".".join(p for p in [*base_parts, module_name] if p)
        else:
            base = module_name
        names.add(base)
        # `from package import submodule` names a module too.
        names.update(f"{base}.{alias}" for alias in aliases if alias != "*")
    return {n for n in names if n}


class _Sources:
    """Resolves module names to files: project modules under `root`, and modules of the
    package a model lives in (found once through importlib)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.external: dict[str, Path] = {}  # top-level package -> folder holding it

    def add_external(self, module: str) -> Path | None:
        top = module.partition(".")[0]
        if top in PROJECT_PACKAGES:
            return _module_file(module, self.root)
        loaded = sys.modules.get(module)
        origin = getattr(loaded, "__file__", None)
        if origin is None:
            spec = importlib.util.find_spec(module)
            origin = spec.origin if spec else None
        if origin is None:
            return None
        path = Path(origin).resolve()
        depth = module.count(".") + (1 if path.name == "__init__.py" else 0)
        self.external[top] = path.parents[depth]
        return path

    def file(self, module: str) -> Path | None:
        top = module.partition(".")[0]
        if top in PROJECT_PACKAGES:
            return _module_file(module, self.root)
        if top in self.external:
            return _module_file(module, self.external[top])
        return None

    def label(self, path: Path) -> str:
        for base in (self.root, *self.external.values()):
            if path.is_relative_to(base):
                return path.relative_to(base).as_posix()
        return path.name


def _covered(model: str | None, root: Path | None) -> tuple[_Sources, list[Path]]:
    sources = _Sources(Path(root or PROJECT_ROOT).resolve())
    pending: list[str] = list(RECIPE_MODULES)
    if model is not None:
        from bench.registry import get_entry

        module = get_entry(model).factory.__module__
        sources.add_external(module)
        pending.append(module)
    seen: set[str] = set()
    files: dict[Path, None] = {}
    while pending:
        name = pending.pop()
        if name in seen or any(name == n or name.startswith(n + ".") for n in NOT_FOLLOWED):
            continue
        seen.add(name)
        path = sources.file(name)
        if path is None:
            continue
        files[path] = None
        # A module's packages run their `__init__` on import: cover those too.
        parent = name.rpartition(".")[0]
        if parent:
            pending.append(parent)
        pending.extend(_imported_names(path, name))
    return sources, sorted(files, key=sources.label)


def code_files(model: str | None = None, *, root: Path | None = None) -> list[str]:
    """The covered files, as paths relative to the project (or to a plug-in's package)."""
    sources, files = _covered(model, root)
    return [sources.label(path) for path in files]


def _without_docstrings(tree: ast.AST) -> ast.AST:
    """`tree` with the docstring of the module and of every class and function removed."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):  # fmt: skip
                node.body = body[1:] or [ast.Pass()]
    return tree


def normalised_source(path: Path) -> str:
    """What the fingerprint hashes of a file: its syntax tree without docstrings, comments,
    formatting, line numbers, project module paths or message text, so that only an edit of
    what the code does changes it ("" for a file with no code)."""
    return _parsed(path.read_bytes(), str(path))[1]


def code_version(model: str | None = None, *, root: Path | None = None) -> str:
    """16 hex digits of sha256 over the covered files' normalised sources
    (`normalised_source`), sorted, so that neither a file's path nor the order of the files
    enters it: a move, a comment, a docstring, a message or a layout edit keeps it."""
    _, files = _covered(model, root)
    digest = hashlib.sha256()
    for source in sorted(filter(None, (normalised_source(path) for path in files))):
        digest.update(source.encode())
        digest.update(b"\0")
    return digest.hexdigest()[:16]
