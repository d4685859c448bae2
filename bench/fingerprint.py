"""The code fingerprint of a run: a hash of exactly the source that can change its result.

Covered: the recipe (`bench.train`), precision and memory format (`bench.runtime`), the
measuring path (`bench.timing`, whose figures a run logs), the metrics, the model's own module
and, transitively, every module of the project that any of these imports, found by reading
their `import` statements (module level and inside functions) without importing anything.
A model defined outside this repository (a plug-in package or a single file) is covered the
same way: its file and the modules of its own package that it imports.

What is hashed of each file is its syntax tree without docstrings (`normalised_source`):
comments, docstrings and formatting never change a fingerprint; a changed statement does.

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
RECIPE_MODULES = ("bench.train", "bench.runtime", "bench.timing", "bench.evaluate")
#: Never followed, nor their submodules: their effect on a run is hashed another way (the
#: dataset content hash).
NOT_FOLLOWED = frozenset({"bench.data.synth"})
#: Top-level packages of this project.
PROJECT_PACKAGES = ("bench", "tdl", "baselines")

PROJECT_ROOT = Path(__file__).resolve().parent.parent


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
    with level -1 for a plain `import`, and its normalised syntax tree. Keyed by the bytes
    themselves, so a process that fingerprints many runs parses each file once and an edited
    file is parsed again."""
    tree = ast.parse(source, filename=filename)
    imports = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.append((-1, "", tuple(alias.name for alias in node.names)))
        elif isinstance(node, ast.ImportFrom):
            imports.append((node.level, node.module or "", tuple(a.name for a in node.names)))
    dump = ast.dump(_without_docstrings(tree), annotate_fields=False, include_attributes=False)
    return tuple(imports), dump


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
    formatting or line numbers, so that only an edit of what the code does changes it."""
    return _parsed(path.read_bytes(), str(path))[1]


def code_version(model: str | None = None, *, root: Path | None = None) -> str:
    """16 hex digits of sha256 over the covered files' relative paths and normalised source
    (`normalised_source`): a comment, docstring or layout edit keeps the fingerprint."""
    sources, files = _covered(model, root)
    digest = hashlib.sha256()
    for path in files:
        digest.update(sources.label(path).encode())
        digest.update(b"\0")
        digest.update(normalised_source(path).encode())
        digest.update(b"\0")
    return digest.hexdigest()[:16]
