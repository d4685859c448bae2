"""The model registry: one name per model of the paper, one way in.

Model files in `tdl/` and `baselines/` decorate a factory with `@register_model`; the
factories are imported the first time the registry is asked for a model, so importing
`bench` stays cheap. A model file imports `bench.registry` and `bench.contract` only.

Models from outside this repository register the same way, from a module that is imported
after the built-in ones (docs/architecture.md, "Adding a model, adding a table row"):

- a plug-in package names that module in an entry point of the group
  `visforce_bench.models` (`ENTRY_POINT_GROUP`); a plug-in that fails to import is reported
  with a warning (`PluginWarning`) and in the message for an unknown model, and never stops
  the built-in models from working;
- a single file is loaded with `load_model_file` (`bench --model-file PATH`, or the
  os.pathsep-separated list in the environment variable `VISFORCE_MODEL_FILES`, which
  subprocesses inherit).

Contract (docs/architecture.md, "The model contract"): `model(clip)` with `clip` a float
tensor `(B, 3, T, H, W)` returns `(B,)` in (0, 1), the normalised force of the clip's last
frame. Every factory accepts at least `window`, `image_size`, `width` and `dropout`.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import importlib.util
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: importing the registry loads no torch
    import torch.nn as nn

# Modules whose import registers models. Order is the order of `list_models()` families.
_MODEL_MODULES = (
    "baselines.frame_cnn",
    "baselines.cnn_lstm",
    "baselines.c3d_attention_lstm",
    "baselines.densenet3d",
    "baselines.t3d",
    "tdl.network",
)

#: Entry-point group of plug-in packages: each entry point names a module (or
#: module:attribute) whose import registers models.
ENTRY_POINT_GROUP = "visforce_bench.models"
#: Model files (os.pathsep-separated) to load in every process that uses the registry.
MODEL_FILES_ENV = "VISFORCE_MODEL_FILES"


class PluginWarning(UserWarning):
    """A plug-in (entry point or model file) failed to import; built-in models still work."""


class ModelFileError(ImportError):
    """A model file is missing or fails to import; the message names the file and why."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"model file {path}: {reason}")
        self.file, self.reason = str(path), reason


@dataclass(frozen=True)
class ModelEntry:
    name: str
    family: str
    factory: Callable[..., nn.Module]
    description: str


_REGISTRY: dict[str, ModelEntry] = {}
_loaded = False  # built-in modules and entry points imported
_files_loaded = False  # VISFORCE_MODEL_FILES loaded
# Where each plug-in model came from ("entry point mine = mypkg", "file /x/my_model.py").
_SOURCES: dict[str, str] = {}
# The plug-in being imported right now, so `register_model` can record `_SOURCES`.
_current_source: str | None = None
# Plug-ins that failed to import: their label -> "ErrorType: message".
_PLUGIN_ERRORS: dict[str, str] = {}
# Model files loaded so far: resolved path -> its module.
_MODEL_FILES: dict[Path, ModuleType] = {}


def register_model(
    fn: Callable[..., nn.Module] | None = None, *, family: str | None = None
) -> Callable:
    """Register a model factory under its function name.

    Usable bare (`@register_model`) or with a family (`@register_model(family="tdl")`);
    without one, the family is the last part of the defining module's name.
    """

    def decorate(factory: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        name = factory.__name__
        if name in _REGISTRY and _REGISTRY[name].factory is not factory:
            raise ValueError(f"model {name!r} is registered twice")
        doc = (factory.__doc__ or "").strip().splitlines()
        _REGISTRY[name] = ModelEntry(
            name=name,
            family=family or factory.__module__.rsplit(".", 1)[-1],
            factory=factory,
            description=doc[0] if doc else "",
        )
        if _current_source is not None:
            _SOURCES[name] = _current_source
        else:
            _SOURCES.pop(name, None)
        return factory

    return decorate(fn) if fn is not None else decorate


@contextlib.contextmanager
def _registering_from(source: str) -> Iterator[None]:
    """Attribute the models registered inside the block to the plug-in `source`; where the
    block fails, unregister them again, so a fixed plug-in can be loaded once more."""
    global _current_source
    previous, _current_source = _current_source, source
    before = set(_REGISTRY)
    try:
        yield
    except BaseException:
        for name in set(_REGISTRY) - before:
            del _REGISTRY[name]
            _SOURCES.pop(name, None)
        raise
    finally:
        _current_source = previous


# ---- loading: built-in modules, then entry points, then VISFORCE_MODEL_FILES ------------


def _load_all() -> None:
    """Import the built-in model modules, then every plug-in: entry points, then the files
    of `VISFORCE_MODEL_FILES` (each step once per process, until `reload_plugins`)."""
    global _files_loaded
    _load_modules()
    if _files_loaded:
        return
    _files_loaded = True
    for path in model_files_from_env():
        try:
            load_model_file(path)
        except ModelFileError as err:
            _plugin_failed(f"model file {path} (from {MODEL_FILES_ENV})", err.reason)


def _load_modules() -> None:
    """The built-in model modules, then the entry points."""
    global _loaded
    if _loaded:
        return
    for module in _MODEL_MODULES:
        importlib.import_module(module)
    # Set before the entry points: a plug-in that looks models up on import recurses no more.
    _loaded = True
    _load_entry_points()


def _load_entry_points() -> None:
    """Import the module of every entry point of `ENTRY_POINT_GROUP`; one that fails to
    import is warned about and remembered, so a broken plug-in never breaks the rest."""
    for point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        label = f"entry point {point.name} = {point.value}"
        try:
            with _registering_from(label):
                point.load()
        except Exception as err:  # a plug-in's import may raise anything
            _plugin_failed(label, f"{type(err).__name__}: {err}")


def _plugin_failed(label: str, text: str) -> None:
    """Remember a plug-in that failed and warn once about it (again only after
    `reload_plugins`)."""
    if _PLUGIN_ERRORS.get(label) == text:
        return
    _PLUGIN_ERRORS[label] = text
    # warn_explicit: no source line of this file under the message, which is about a plug-in.
    warnings.warn_explicit(
        f"plug-in {label} failed to load ({text}); its models are not available, the "
        "other models are",
        PluginWarning,
        filename="visforce-bench",
        lineno=0,
    )


def reload_plugins() -> None:
    """Read the entry points and `VISFORCE_MODEL_FILES` again at the next look-up.

    For a process in which a plug-in was installed or fixed after the registry was first
    used (and for tests). Modules already imported are not imported again, and models
    already registered stay registered.
    """
    global _loaded, _files_loaded
    _loaded = _files_loaded = False
    _PLUGIN_ERRORS.clear()


def model_files_from_env() -> list[str]:
    """The model files named in `VISFORCE_MODEL_FILES` (os.pathsep-separated), in order."""
    text = os.environ.get(MODEL_FILES_ENV, "")
    return [part.strip() for part in text.split(os.pathsep) if part.strip()]


def loaded_model_files() -> list[str]:
    """The absolute paths of the model files loaded so far, in loading order."""
    return [str(p) for p, m in _MODEL_FILES.items() if sys.modules.get(m.__name__) is m]


# ---- single files ------------------------------------------------------------------------


def load_model_file(path: str | os.PathLike) -> ModuleType:
    """Import the Python file `path` as a module whose import registers models, once.

    The module is named after the file (`my_model.py` -> `my_model`), the same name in every
    process, and is in `sys.modules` before its code runs, so dataclasses and pickling find
    it. That name is also how the run cache's code fingerprint (`bench.lifecycle.fingerprint`) finds
    the file again, so editing the file invalidates its runs. Built-in models and entry
    points are loaded first, so they keep their place in `list_models()`. Raises
    ModelFileError, naming the file, when it is missing, badly named or fails to import.
    """
    _load_modules()
    resolved = Path(path).expanduser().resolve()
    if not resolved.is_file():
        raise ModelFileError(path, "no such file")
    name = _module_name(path, resolved)
    loaded = sys.modules.get(name)
    if loaded is not None:  # this very file, loaded before or imported by its name
        _MODEL_FILES[resolved] = loaded
        return loaded
    spec = importlib.util.spec_from_file_location(name, resolved)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        with _registering_from(f"file {resolved}"):
            spec.loader.exec_module(module)
    except Exception as err:  # a user's file may raise anything on import
        sys.modules.pop(name, None)
        raise ModelFileError(path, f"{type(err).__name__}: {err}") from err
    _MODEL_FILES[resolved] = module
    return module


def _module_name(path: str | os.PathLike, resolved: Path) -> str:
    """The module name of a model file: its stem. Refused where that is no identifier, or
    where another module goes by that name (loaded, or importable from sys.path): the file
    would shadow it."""
    name = resolved.stem
    if resolved.suffix != ".py" or not name.isidentifier():
        raise ModelFileError(path, "a model file must be NAME.py with NAME a Python identifier")
    loaded = sys.modules.get(name)
    if loaded is not None:
        origin = getattr(loaded, "__file__", None)
    else:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            return name
        origin = spec.origin
    if origin is None or Path(origin).resolve() != resolved:
        raise ModelFileError(
            path,
            f"its module name {name!r} is already taken by {origin or 'a built-in module'}; "
            "rename the file",
        )
    return name


# ---- look-ups ----------------------------------------------------------------------------


def list_models() -> list[str]:
    """Names of every registered model, in registration order (built-in ones first)."""
    _load_all()
    return list(_REGISTRY)


def model_source(name: str) -> str:
    """Where a registered model comes from: "built-in", the plug-in ("entry point mine =
    mypkg", "file /path/my_model.py"), or "module NAME" for one registered by an import."""
    module = get_entry(name).factory.__module__
    if module in _MODEL_MODULES:
        return "built-in"
    return _SOURCES.get(name, f"module {module}")


def _unknown_model_message(name: str) -> str:
    """The error for an unknown model: the built-in and plug-in models there are, and the
    plug-ins that failed to load (the model asked for may have been one of theirs)."""
    builtin = [n for n in _REGISTRY if model_source(n) == "built-in"]
    plugins = [f"{n} [{model_source(n)}]" for n in _REGISTRY if model_source(n) != "built-in"]
    message = f"unknown model {name!r}; known models: {', '.join(builtin) or '(none)'} (built-in)"
    if plugins:
        message += f"; {', '.join(plugins)} (plug-in)"
    if _PLUGIN_ERRORS:
        failed = "; ".join(f"{label}: {text}" for label, text in _PLUGIN_ERRORS.items())
        message += f". Plug-ins that failed to load: {failed}"
    return message


def get_entry(name: str) -> ModelEntry:
    _load_all()
    if name not in _REGISTRY:
        raise KeyError(_unknown_model_message(name))
    return _REGISTRY[name]


def create_model(name: str, **kwargs) -> nn.Module:
    """Build a registered model: `create_model("tdl_simplified", window=32, width=0.25)`."""
    return get_entry(name).factory(**kwargs)


def model_arguments(name: str) -> dict[str, object]:
    """The keyword arguments a model accepts, with their defaults (`inspect.signature`)."""
    import inspect

    parameters = inspect.signature(get_entry(name).factory).parameters.values()
    return {
        p.name: p.default
        for p in parameters
        if p.kind is p.KEYWORD_ONLY or p.kind is p.POSITIONAL_OR_KEYWORD
    }
