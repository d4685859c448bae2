"""The model registry: one name per model of the paper, one way in.

Model files in `tdl/` and `baselines/` decorate a factory with `@register_model`; the
factories are imported the first time the registry is asked for a model, so importing
`bench` stays cheap. A model file imports `bench.registry` and `bench.contract` only.

Contract (docs/architecture.md, "The model contract"): `model(clip)` with `clip` a float
tensor `(B, 3, T, H, W)` returns `(B,)` in (0, 1), the normalised force of the clip's last
frame. Every factory accepts at least `window`, `image_size`, `width` and `dropout`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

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


@dataclass(frozen=True)
class ModelEntry:
    name: str
    family: str
    factory: Callable[..., nn.Module]
    description: str


_REGISTRY: dict[str, ModelEntry] = {}
_loaded = False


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
        return factory

    return decorate(fn) if fn is not None else decorate


def _load_all() -> None:
    global _loaded
    if _loaded:
        return
    for module in _MODEL_MODULES:
        importlib.import_module(module)
    _loaded = True


def list_models() -> list[str]:
    """Names of every registered model, in registration order."""
    _load_all()
    return list(_REGISTRY)


def get_entry(name: str) -> ModelEntry:
    _load_all()
    if name not in _REGISTRY:
        known = ", ".join(_REGISTRY)
        raise KeyError(f"unknown model {name!r}; known models: {known}")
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
