"""A trained run as an MLflow pyfunc model: uint8 clips in, force in newtons out.

The run's `model/state_dict.pt` artifact holds the best weights only; turning them into
forces also needs the network's factory arguments, the image statistics and the force
min-max of the training fold, the window, the resolution and the precision. `ForceModel`
bundles all of them, so a model from the registry (`models:/NAME/VERSION`) predicts exactly
as the run's test step did (`bench.recipe.train.predict` and `_prepare`):

    uint8 clips (B, 3, T, S, S), laid out as the loader lays them out (channels_last_3d)
      -> on the device -> standardised with the run's mean/std (`standardize`)
      -> the run's memory format (`Runtime.inputs`) -> the network under the run's autocast
      -> float32 normalised force -> float64 -> newtons (the inverse of the force min-max).

The harness logs it with every run under the name `force_model` (`log_force_model`); the run's
`model/` artifact is left as it was. The pickled model holds no weights: they travel as the
artifact `weights` and the settings as `spec` (force_model.json), both read in
`load_context`. The model is self-contained: the project's packages it imports (`bench`,
`tdl`, `baselines`, without bytecode) travel with it as MLflow `code_paths`, and its
requirements pin the third-party packages they import, so `mlflow models serve
--env-manager virtualenv` or `mlflow models build-docker` can build an environment from the
model alone. (A plug-in model's own file is not bundled: load it beside the model.)
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from importlib import metadata as package_metadata
from pathlib import Path

import mlflow.pyfunc
import numpy as np
import torch

#: Name of the logged model of a run (its own artifact location, beside the run's `model/`).
MODEL_NAME = "force_model"
SPEC_FILE = "force_model.json"
#: What the bundled packages import when a model loads and predicts (mlflow is added by
#: MLflow itself); `tests/test_serving.py` loads a model in an environment holding only these.
_REQUIREMENTS = ("torch", "torchvision", "numpy", "pandas")
#: The project's packages a loading environment imports, bundled with the model.
_PACKAGES = ("bench", "tdl", "baselines")


def force_spec(config, description: dict) -> dict:
    """Everything `ForceModel` needs from a run, as JSON: the factory call, the input size,
    the precision and the normalisation constants (`Normalisation.to_dict`), and the run's
    whole config.json (`description`) for provenance."""
    return {
        "model": config.model,
        "model_kwargs": config.model_kwargs(),
        "window": config.window,
        "image_size": config.image_size,
        "amp": config.amp,
        "channels_last": config.channels_last,
        "normalisation": description["normalisation"],
        "run": description,
    }


class ForceModel(mlflow.pyfunc.PythonModel):
    """The network of one run with its preprocessing and the inverse force scaling.

    `predict(context, clips)` takes uint8 clips `(B, 3, window, image_size, image_size)` (RGB,
    as the frame cache holds them) and returns float64 `(B,)` forces in newtons. The device is
    the model config's `device` (auto | cpu | cuda; `mlflow.pyfunc.load_model(uri,
    model_config={"device": "cpu"})`), `auto` by default.
    """

    def load_context(self, context) -> None:
        """Build the network from the `spec` and `weights` artifacts (MLflow calls this)."""
        config = context.model_config or {}
        self.load(context.artifacts["spec"], context.artifacts["weights"],
                  device=config.get("device", "auto"))  # fmt: skip

    def load(self, spec_path: str | Path, weights_path: str | Path, *, device: str = "auto"):
        """Build the network from a spec file and a state dict (without MLflow); returns self."""
        from bench.data.normalize import ForceScaler, ImageStats
        from bench.recipe.runtime import Runtime
        from bench.registry import create_model

        spec = json.loads(Path(spec_path).read_text())
        norm = spec["normalisation"]
        self.spec = spec
        self.window, self.image_size = int(spec["window"]), int(spec["image_size"])
        self.runtime = Runtime.create(device, spec["amp"], bool(spec["channels_last"]))
        self.scaler = ForceScaler(float(norm["force_min"]), float(norm["force_max"]))
        self.stats = ImageStats.from_dict({"mean": norm["image_mean"], "std": norm["image_std"]})
        network = create_model(spec["model"], **spec["model_kwargs"])
        weights = torch.load(weights_path, map_location="cpu", weights_only=True)
        network.load_state_dict(weights)
        self.network = self.runtime.model(network).eval()
        return self

    def predict(self, context, model_input: np.ndarray, params=None) -> np.ndarray:
        """Forces in newtons (float64, one per clip) of uint8 clips (B, 3, T, S, S)."""
        return self.predict_newtons(model_input)

    @torch.inference_mode()
    def predict_newtons(self, clips) -> np.ndarray:
        """The recipe's `_prepare` and `predict` on one batch, then the inverse min-max."""
        from bench.data.normalize import standardize

        batch = self._as_tensor(clips)
        batch = standardize(batch.to(self.runtime.device, non_blocking=True), self.stats)
        with self.runtime.autocast():
            pred = self.network(self.runtime.inputs(batch))
        normalised = pred.float().cpu().numpy().astype(np.float64)
        return np.asarray(self.scaler.inverse(normalised), dtype=np.float64)

    def _as_tensor(self, clips) -> torch.Tensor:
        """`clips` checked, as a uint8 tensor with the loader's strides (channels_last_3d:
        the cache is channels-last), so the network sees the very layout it saw in testing."""
        array = np.asarray(clips)
        expected = (3, self.window, self.image_size, self.image_size)
        if array.ndim != 5 or array.shape[1:] != expected or array.dtype != np.uint8:
            raise ValueError(
                f"clips: expected uint8 of shape (B, {', '.join(map(str, expected))}), got "
                f"{array.dtype} {array.shape}"
            )
        if not array.flags.writeable:
            array = array.copy()  # torch refuses to wrap a read-only buffer silently
        return torch.from_numpy(array).contiguous(memory_format=torch.channels_last_3d)


def force_signature(window: int, image_size: int):
    """uint8 clips (-1, 3, window, S, S) -> float64 forces (-1,) in newtons."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    clips = TensorSpec(np.dtype(np.uint8), (-1, 3, window, image_size, image_size))
    force = TensorSpec(np.dtype(np.float64), (-1,))
    return ModelSignature(inputs=Schema([clips]), outputs=Schema([force]))


def example_clip(data, window: int, image_size: int) -> np.ndarray:
    """One real clip (the first test target's window) as the input example; zeros when the
    frame cache is not at hand."""
    cache, split = getattr(data, "cache", None), getattr(data, "split", None)
    if cache is None or split is None or len(split.test) == 0:
        return np.zeros((1, 3, window, image_size, image_size), dtype=np.uint8)
    target = int(split.test[0])
    clip = np.asarray(cache[target - window + 1 : target + 1])  # (T, S, S, 3)
    return np.ascontiguousarray(clip.transpose(3, 0, 1, 2)[None])


def bundle_code(folder: Path) -> list[str]:
    """Copies of the project's packages under `folder` (source only: no __pycache__), the
    `code_paths` of a logged force model; MLflow puts them on sys.path when it loads one."""
    import importlib
    import shutil

    paths = []
    for name in _PACKAGES:
        source = Path(importlib.import_module(name).__file__).resolve().parent
        target = Path(folder) / name
        shutil.copytree(source, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        paths.append(str(target))
    return paths


def pip_requirements() -> list[str]:
    """The installed versions of what the model imports, pinned without local tags (e.g.
    torch 2.4.1+cu121 -> torch==2.4.1), so MLflow infers nothing (no subprocess, no network)."""
    pins = []
    for name in _REQUIREMENTS:
        try:
            pins.append(f"{name}=={package_metadata.version(name).split('+')[0]}")
        except package_metadata.PackageNotFoundError:
            continue
    return pins


@contextlib.contextmanager
def _no_artifact_progress_bars():
    """MLflow's "Downloading artifacts" bars off while it copies the model's local files
    (two bars per run on stderr, where a run with progress=False prints none)."""
    name = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
    previous = os.environ.get(name)
    os.environ[name] = "false"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = previous


def log_force_model(config, data, trained, description: dict, weights: str | Path) -> str:
    """Log the run's `ForceModel` to the active MLflow run as `force_model`; returns its URI.

    `weights` is the best state dict as saved for the run's `model/state_dict.pt`, `trained`
    the recipe's result (for the best epoch) and `description` the run's config.json. The
    signature and a one-clip input example let MLflow check the model as it logs it (one
    forward pass) and let the registry show what it takes.
    """
    with tempfile.TemporaryDirectory() as tmp, _no_artifact_progress_bars():
        spec_path = Path(tmp) / SPEC_FILE
        spec_path.write_text(json.dumps(force_spec(config, description), indent=2, default=str))
        info = mlflow.pyfunc.log_model(
            name=MODEL_NAME,
            python_model=ForceModel(),
            artifacts={"spec": str(spec_path), "weights": str(weights)},
            signature=force_signature(config.window, config.image_size),
            input_example=example_clip(data, config.window, config.image_size),
            pip_requirements=pip_requirements(),
            code_paths=bundle_code(Path(tmp) / "code"),
            model_config={"device": "auto"},
            metadata={
                "bench.model": config.model,
                "bench.config_hash": description.get("config_hash"),
                "window": config.window,
                "image_size": config.image_size,
                "best_epoch": trained.state.best_epoch,
                "output": "force in newtons",
            },
        )
    return info.model_uri


__all__ = ["MODEL_NAME", "ForceModel", "bundle_code", "force_signature", "log_force_model"]
