"""`bench export`: a run's force model as one ONNX or torch.export (.pt2) file, checked.

The run's logged pyfunc model (`force_model`, see `bench.force_model`) needs this project,
MLflow and the run's settings to load. An exported file needs neither: `ExportedForce` puts
the whole path from pixels to newtons into one plain module, and the exporter traces it:

    uint8 clips (B, 3, T, S, S)
      -> float32 -> minus the run's per-channel image mean, times 1/std (`standardize`)
      -> the network (eval mode, fp32, contiguous memory; no autocast, no channels_last)
      -> fmin + y * (fmax - fmin) (the inverse of `ForceScaler`) -> float32 newtons (B,).

The batch is dynamic (1..4096 clips); window and resolution are fixed by the run. `bench
export RUN_ID --format onnx|pt2` downloads the run's logged model, exports it, runs the file
and the eager `ForceModel` on the run's first test clips (rebuilt from the run's config:
dataset, split, the frames of each window decoded as the frame cache decodes them; the
model's logged input example when the dataset is gone or has changed) and, when the largest
difference is within the tolerance, logs the file to the run as `export/force_model.onnx`
(or `.pt2`) with the metric `export_<fmt>_max_abs_diff_n` and the tags `bench.export.<fmt>`
and `bench.export.<fmt>.checked_on`. The run's own params, tags and artifacts stay as they are.

`bench.serving.engines` loads such files as engines with the interface of
`bench.serving.models.LoadedModel` (`OnnxForceModel`, `ExportedProgramModel`,
`load_exported`, `onnx_for_run`).

Mistakes (an unknown or unfinished run, a run without a logged model or without an export,
a network the exporter cannot trace, a file that does not load, a difference beyond the
tolerance) raise `bench.serving.models.UsageError` naming the argument; the command prints
`error: ...` and exits with status 2, having logged nothing. Heavy imports (torch, MLflow,
onnxruntime) happen inside the functions, so `bench --help` stays fast.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.serving.engines import (
    EXPORT_DIR,
    EXPORT_STEM,
    FORMATS,
    artifact_path,
    check_clips,
    first_line,
    load_exported,
)
from bench.serving.models import UsageError
from bench.serving.video import clips_at

#: The dynamic batch dimension of every exported file.
MAX_BATCH = 4096
#: Clips per forward pass while the export is checked.
CHECK_BATCH = 16


# --------------------------------------------------------------------------- the module


@functools.cache
def _exported_force_class():
    """`ExportedForce`, defined once on first use, so that importing this module imports no
    torch (`from bench.serving.export import ExportedForce` finds it through `__getattr__`)."""
    import torch

    class ExportedForce(torch.nn.Module):
        """The network of a loaded `ForceModel` between its standardisation and its inverse
        force min-max: uint8 clips (B, 3, T, S, S) -> float32 forces (B,) in newtons.

        The network is a copy in eval mode with fp32 weights in contiguous memory, whatever
        the run's precision and memory format; the image mean and 1/std (computed in float32
        as `standardize` computes it) are buffers, the force range is two constants.
        """

        def __init__(self, force_model) -> None:
            import copy

            super().__init__()
            network = copy.deepcopy(force_model.network).to("cpu").float().eval()
            for tensor in [*network.parameters(), *network.buffers()]:
                tensor.data = tensor.data.contiguous()
            self.network = network
            stats = force_model.stats
            mean = torch.tensor(stats.mean, dtype=torch.float32).view(1, 3, 1, 1, 1)
            inv_std = 1.0 / torch.tensor(stats.std, dtype=torch.float32)
            self.register_buffer("image_mean", mean)
            self.register_buffer("image_inv_std", inv_std.view(1, 3, 1, 1, 1))
            self.fmin = float(force_model.scaler.fmin)
            self.span = float(force_model.scaler.fmax) - float(force_model.scaler.fmin)
            self.window, self.image_size = force_model.window, force_model.image_size

        def forward(self, clips: torch.Tensor) -> torch.Tensor:
            x = (clips.to(torch.float32) - self.image_mean) * self.image_inv_std
            y = self.network(x).to(torch.float32).reshape(-1)
            return self.fmin + y * self.span

    return ExportedForce


def __getattr__(name: str):
    """`ExportedForce`, built on first access."""
    if name == "ExportedForce":
        return _exported_force_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def exported_force(force_model):
    """`ExportedForce(force_model)` in eval mode."""
    return _exported_force_class()(force_model).eval()


# --------------------------------------------------------------------------- exporting


def export_model(force_model, fmt: str, path: Path) -> Path:
    """Write `force_model` (a loaded `bench.force_model.ForceModel`) to `path` as `fmt`
    (onnx | pt2) with a dynamic batch; returns `path`. A network the exporter cannot trace
    is a UsageError naming `--format` and the exporter's first line."""
    import torch

    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    module = exported_force(force_model)
    # Two clips: a batch of one would be specialised to 1 by the tracer.
    example = torch.zeros((2, 3, module.window, module.image_size, module.image_size),
                          dtype=torch.uint8)  # fmt: skip
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    path = Path(path)
    try:
        with _known_exporter_warnings_off():
            _export(module, example, batch, fmt, path)
    except Exception as err:  # the exporters raise many kinds; the message is what matters
        model = getattr(force_model, "spec", {}).get("model", "?")
        raise UsageError(
            f"--format {fmt}: the network of model {model} cannot be exported: {first_line(err)}"
        ) from err
    return path


def _export(module, example, batch, fmt: str, path: Path) -> None:
    """`module` traced on `example` with a dynamic batch, written to `path` as `fmt`."""
    import torch

    if fmt == "onnx":
        torch.onnx.export(
            module,
            (example,),
            str(path),
            dynamo=True,
            dynamic_shapes=({0: batch},),
            input_names=["clips"],
            output_names=["force"],
            external_data=False,  # one file: the weights inside the graph
            verbose=False,
        )
    else:
        program = torch.export.export(module, (example,), dynamic_shapes=({0: batch},))
        torch.export.save(program, str(path))


@contextlib.contextmanager
def _known_exporter_warnings_off():
    """Two warnings torch's tracer gives for every LSTM, about torch itself, not the model:
    its LSTM decomposition's `_check_is_size` (a FutureWarning) and the LSTM's
    `_flat_weights` list, refreshed when the tracer swaps in its parameters."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="_check_is_size will be removed",
                                category=FutureWarning)  # fmt: skip
        warnings.filterwarnings("ignore", message=r"The tensor attributes .*_flat_weights",
                                category=UserWarning)  # fmt: skip
        yield


# --------------------------------------------------------------------------- a run's export


@dataclass(frozen=True)
class ExportResult:
    """What `export_run` made: `path`, the copy asked for (None without one); the format;
    the largest |exported - eager| in newtons over `n_clips` clips, `checked_on` saying which
    ("64 test clips" or "the input example"); and the file's run-relative `artifact_path`."""

    path: Path | None
    fmt: str
    max_abs_diff_n: float
    n_clips: int
    artifact_path: str
    checked_on: str


def export_run(
    run_id: str,
    fmt: str,
    *,
    max_clips: int = 64,
    tolerance: float = 1e-4,
    out: Path | None = None,
) -> ExportResult:
    """Export run `run_id`'s force model as `fmt`, check it on the run's first `max_clips`
    test clips against the eager model, and log it to the run (`artifact_path(fmt)`, the
    metric and the two tags); with `out`, also copy the file there. A difference beyond
    `tolerance` newtons is a UsageError naming `--format`, and nothing is logged."""
    from mlflow.tracking import MlflowClient

    from bench.serving.models import logged_model_uri

    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if isinstance(max_clips, bool) or not isinstance(max_clips, int) or max_clips < 1:
        raise UsageError(f"--max-clips: expected a positive integer, got {max_clips!r}")
    uri = logged_model_uri(run_id, argument="RUN_ID", purpose="to export")
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        force_model, model_dir = _download_force_model(uri, Path(tmp) / "model", run_id)
        clips, checked_on = _check_inputs(force_model, model_dir, max_clips)
        path = export_model(force_model, fmt, Path(tmp) / f"{EXPORT_STEM}{FORMATS[fmt]}")
        engine = load_exported(path, argument="--format")
        diff = _max_abs_diff(force_model, engine, clips)
        if not diff <= tolerance:  # NaN too
            amp = force_model.spec.get("amp", "off")
            why = (f"; the run's network ran under {amp} autocast, the export computes in fp32"
                   if amp != "off" else "")  # fmt: skip
            raise UsageError(
                f"--format {fmt}: the exported model differs from the run's model by up to "
                f"{diff:.3g} N on {checked_on}, more than the tolerance of {tolerance:g} N{why}; "
                "nothing was logged"
            )
        copy = _copy_out(path, out) if out is not None else None
        client = MlflowClient()
        name = artifact_path(fmt)
        client.log_artifact(run_id, str(path), artifact_path=EXPORT_DIR)
        client.log_metric(run_id, f"export_{fmt}_max_abs_diff_n", float(diff))
        client.set_tag(run_id, f"bench.export.{fmt}", name)
        client.set_tag(run_id, f"bench.export.{fmt}.checked_on", checked_on)
        if fmt == "onnx":
            model_uri = log_onnx_model(run_id, path, clips[:1], force_model)
            client.set_tag(run_id, "bench.export.onnx.model", model_uri)
    return ExportResult(copy, fmt, float(diff), len(clips), name, checked_on)


#: Name of the logged ONNX model of a run (beside its pyfunc `force_model`).
ONNX_MODEL_NAME = "force_model_onnx"


def onnx_signature(window: int, image_size: int):
    """uint8 clips (-1, 3, window, S, S) -> float32 forces (-1,) in newtons: the exported
    graph's own types (the pyfunc model's output is float64)."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    clips = TensorSpec(np.dtype(np.uint8), (-1, 3, window, image_size, image_size), "clips")
    force = TensorSpec(np.dtype(np.float32), (-1,), "force")
    return ModelSignature(inputs=Schema([clips]), outputs=Schema([force]))


def log_onnx_model(run_id: str, path: Path, example: np.ndarray, force_model) -> str:
    """The ONNX file as an MLflow model of its own (the onnx flavor, served by ONNX Runtime
    with no project code), linked to run `run_id` in the run's experiment; its URI."""
    import mlflow
    import mlflow.onnx
    import onnx
    from mlflow.models import Model

    run = mlflow.MlflowClient().get_run(run_id)
    # Created here, in the run's experiment, rather than by `Model.log`, which would file it
    # under the process's active experiment (and `set_experiment` would change that for the
    # caller).
    logged = mlflow.initialize_logged_model(
        name=ONNX_MODEL_NAME, source_run_id=run_id, experiment_id=run.info.experiment_id,
        params={key: str(value) for key, value in run.data.params.items()},
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = Model.log(
            artifact_path=None,  # MLflow 3 names a model by `name`
            name=ONNX_MODEL_NAME,
            flavor=mlflow.onnx,
            run_id=run_id,
            model_id=logged.model_id,
            onnx_model=onnx.load(str(path)),
            onnx_execution_providers=["CPUExecutionProvider"],  # the graph was checked there
            signature=onnx_signature(force_model.window, force_model.image_size),
            input_example=np.ascontiguousarray(example),
            metadata={
                "bench.model": force_model.spec.get("model"),
                "output": "force in newtons (float32)",
            },  # fmt: skip
        )
    return info.model_uri


def _download_force_model(uri: str, dst: Path, run_id: str):
    """(the logged model of `uri` as a `ForceModel` on the CPU, its downloaded folder)."""
    import mlflow
    from mlflow.exceptions import MlflowException
    from mlflow.models import Model

    from bench.force_model import ForceModel, _no_artifact_progress_bars

    dst.mkdir(parents=True, exist_ok=True)
    try:
        with _no_artifact_progress_bars():
            model_dir = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri,
                                                                 dst_path=str(dst)))  # fmt: skip
        artifacts = Model.load(str(model_dir)).flavors["python_function"]["artifacts"]
        spec, weights = (model_dir / artifacts[k]["path"] for k in ("spec", "weights"))
    except (MlflowException, OSError, KeyError, TypeError) as err:
        raise UsageError(f"RUN_ID {run_id!r}: its model {uri} cannot be read ({err})") from err
    try:
        return ForceModel().load(spec, weights, device="cpu"), model_dir
    except KeyError as err:  # a model of a plug-in that is not loaded in this process
        raise UsageError(f"RUN_ID {run_id!r}: {err.args[0]} (load a model of your own with "
                         "--model-file or its entry point)") from err  # fmt: skip


def _check_inputs(force_model, model_dir: Path, max_clips: int) -> tuple[np.ndarray, str]:
    """(clips, what they are): the run's first `max_clips` test clips, or the model's input
    example when the run's dataset cannot be read or is no longer the one it trained on."""
    from mlflow.models import Model

    clips = _test_clips(force_model.spec.get("run", {}), force_model.window,
                        force_model.image_size, max_clips)  # fmt: skip
    if clips is not None:
        return clips, f"{len(clips)} test clips"
    example = Model.load(str(model_dir)).load_input_example(str(model_dir))
    if example is None:
        raise UsageError("RUN_ID: the run's dataset is not at hand and its model has no "
                         "input example: nothing to check the export on")  # fmt: skip
    return check_clips(example, force_model.window, force_model.image_size), "the input example"


def _test_clips(description: dict, window: int, image_size: int, max_clips: int):
    """The first `max_clips` test clips of the run `description` (its config.json) describes,
    uint8 (n, 3, T, S, S), each frame decoded as the frame cache decodes it; None when the
    dataset is missing, unreadable or not the content the run trained on."""
    from bench.data.cache import decode_frame
    from bench.recipe.config import RunConfig
    from bench.recipe.prepare import prepare_data

    known = {f.name for f in dataclasses.fields(RunConfig)}
    try:
        stored = description["config"]
        config = RunConfig(**{k: v for k, v in stored.items() if k in known})
        data = prepare_data(config, progress=False)
    except (KeyError, TypeError, ValueError, OSError):  # DatasetError is a ValueError
        return None
    if data.content_hash != description.get("data", {}).get("content_hash"):
        return None
    targets = np.asarray(data.split.test, dtype=np.int64)[:max_clips]
    if len(targets) == 0:
        return None
    paths = data.frames["path"].to_numpy()

    @functools.cache
    def frame(row: int) -> np.ndarray:
        image = decode_frame(str(paths[row]), image_size)
        if image is None:
            raise _Undecodable(paths[row])
        return image

    try:
        return clips_at(frame, [int(t) for t in targets], window)
    except _Undecodable:
        return None


class _Undecodable(Exception):
    """A frame of the run's dataset that does not decode (its path)."""


def _max_abs_diff(force_model, engine, clips: np.ndarray) -> float:
    """max |engine - eager| in newtons over `clips`: a batch of one first (the smallest
    batch the file takes), the rest in batches of CHECK_BATCH; at least two batch sizes."""
    batches = [clips[:1]] + [clips[i : i + CHECK_BATCH] for i in range(1, len(clips), CHECK_BATCH)]
    if len(clips) == 1:
        batches.append(np.concatenate([clips, clips]))
    worst = 0.0
    for batch in batches:
        eager = force_model.predict_newtons(batch)
        exported = engine.predict(batch)
        if exported.shape != eager.shape or not np.isfinite([*exported, *eager]).all():
            return float("nan")  # fails every tolerance
        worst = max(worst, float(np.max(np.abs(exported - eager))))
    return worst


def _copy_out(path: Path, out: Path) -> Path:
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, out)
    except OSError as err:
        raise UsageError(f"--out {out}: cannot be written ({err.strerror or err})") from err
    return out


__all__ = [
    "ExportResult",
    "ExportedForce",  # noqa: F822 (built on first access, see __getattr__)
    "export_model",
    "export_run",
]
