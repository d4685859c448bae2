"""Exported force models as engines: an ONNX file on onnxruntime, a torch.export program.

`bench export` (`bench.serving.export`) writes such a file to a run as
`export/force_model.onnx` (or `.pt2`). Here they are loaded as engines with the interface of
`bench.serving.models.LoadedModel` (`uri`, `window`, `image_size`, `predict(clips)` in
newtons, float64): `load_exported` picks one by the file's suffix, `onnx_for_run` loads a
run's ONNX export. A file that does not load is a `UsageError` naming the argument.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from bench.serving.models import UsageError, known_run

#: Export formats and the suffix of their files.
FORMATS = {"onnx": ".onnx", "pt2": ".pt2"}
#: Where a run keeps its exported files (`export/force_model.onnx`, `export/force_model.pt2`).
EXPORT_DIR = "export"
EXPORT_STEM = "force_model"


def artifact_path(fmt: str) -> str:
    """The run-relative path of an export of format `fmt` (`export/force_model.onnx`)."""
    return f"{EXPORT_DIR}/{EXPORT_STEM}{FORMATS[fmt]}"


def first_line(err: BaseException) -> str:
    """`Type: the first line of the message` (the exporters' messages run to pages)."""
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0]}" if lines else type(err).__name__


def _check_threads(threads: int | None) -> int | None:
    if threads is not None and (isinstance(threads, bool) or int(threads) < 1):
        raise UsageError(f"--threads: expected a positive integer, got {threads!r}")
    return None if threads is None else int(threads)


def check_clips(clips, window: int, image_size: int) -> np.ndarray:
    """`clips` as a C-contiguous, writable uint8 array (B, 3, window, S, S), else a
    ValueError (the message of `ForceModel`'s own check)."""
    array = np.asarray(clips)
    expected = (3, window, image_size, image_size)
    if array.ndim != 5 or array.shape[1:] != expected or array.dtype != np.uint8:
        raise ValueError(
            f"clips: expected uint8 of shape (B, {', '.join(map(str, expected))}), got "
            f"{array.dtype} {array.shape}"
        )
    array = np.ascontiguousarray(array)
    return array if array.flags.writeable else array.copy()  # torch wraps no read-only buffer


class OnnxForceModel:
    """An ONNX export on onnxruntime's CPU provider, all graph optimisations on; `threads`
    sets the session's intra-op thread count (None: onnxruntime's default). Window and
    resolution are the static dimensions of the graph's input `clips`."""

    def __init__(
        self,
        path: str | Path,
        *,
        threads: int | None = None,
        uri: str | None = None,
        argument: str = "--model-file",
    ) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        threads = _check_threads(threads)
        if threads is not None:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as err:  # onnxruntime's own exception types are not public API
            raise UsageError(f"{argument} {path}: not an ONNX model onnxruntime loads "
                             f"({first_line(err)})") from err  # fmt: skip
        (clips,) = self.session.get_inputs()
        shape = clips.shape
        if (
            clips.type != "tensor(uint8)"
            or len(shape) != 5
            or not all(isinstance(d, int) for d in shape[1:])
            or shape[1] != 3
            or shape[3] != shape[4]
        ):
            raise UsageError(
                f"{argument} {path}: not an exported force model (expected one input of uint8 "
                f"clips (batch, 3, T, S, S), got {clips.type} {shape})"
            )
        self.input_name = clips.name
        self.uri = uri or str(path)
        self.window, self.image_size = int(shape[2]), int(shape[3])

    def predict(self, clips: np.ndarray) -> np.ndarray:
        """Forces in newtons (float64, one per clip) of uint8 clips (B, 3, T, S, S)."""
        batch = check_clips(clips, self.window, self.image_size)
        (force,) = self.session.run(None, {self.input_name: batch})
        return np.asarray(force, dtype=np.float64).reshape(-1)


class ExportedProgramModel:
    """A torch.export file (.pt2) as a module, run under `torch.inference_mode()`; `threads`
    sets torch's intra-op thread count (process-wide). Window and resolution are the static
    dimensions of the program's input."""

    def __init__(
        self,
        path: str | Path,
        *,
        threads: int | None = None,
        uri: str | None = None,
        argument: str = "--model-file",
    ) -> None:
        import torch

        threads = _check_threads(threads)
        if threads is not None:
            torch.set_num_threads(threads)
        try:
            program = torch.export.load(str(path))
        except Exception as err:  # a zip that is not a program, a newer format, ...
            raise UsageError(f"{argument} {path}: not a torch.export program torch loads "
                             f"({first_line(err)})") from err  # fmt: skip
        names = set(program.graph_signature.user_inputs)
        inputs = [n for n in program.graph.nodes if n.op == "placeholder" and n.name in names]
        shape = tuple(inputs[0].meta["val"].shape) if len(inputs) == 1 else ()
        static = [d for d in shape[1:] if isinstance(d, int)]
        if len(shape) != 5 or len(static) != 4 or shape[1] != 3 or shape[3] != shape[4]:
            raise UsageError(
                f"{argument} {path}: not an exported force model (expected one input of uint8 "
                f"clips (batch, 3, T, S, S), got {shape or 'none'})"
            )
        self.module = program.module()
        self.uri = uri or str(path)
        self.window, self.image_size = int(shape[2]), int(shape[3])

    def predict(self, clips: np.ndarray) -> np.ndarray:
        """Forces in newtons (float64, one per clip) of uint8 clips (B, 3, T, S, S)."""
        import torch

        batch = check_clips(clips, self.window, self.image_size)
        with torch.inference_mode():
            force = self.module(torch.from_numpy(batch))
        return force.detach().to(torch.float64).numpy().reshape(-1)


def load_exported(
    path: str | Path, *, threads: int | None = None, argument: str = "--model-file"
) -> OnnxForceModel | ExportedProgramModel:
    """An exported file as an engine, by its suffix (.onnx or .pt2); a missing file or
    another suffix is a UsageError naming `argument`."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{argument} {path}: no such file")
    if path.suffix == FORMATS["onnx"]:
        return OnnxForceModel(path, threads=threads, argument=argument)
    if path.suffix == FORMATS["pt2"]:
        return ExportedProgramModel(path, threads=threads, argument=argument)
    raise UsageError(
        f"{argument} {path}: expected an exported force model ending in "
        f"{' or '.join(FORMATS.values())}"
    )


def onnx_for_run(
    run_id: str, *, threads: int | None = None, argument: str = "--run"
) -> OnnxForceModel:
    """The ONNX export of run `run_id` (`export/force_model.onnx`) on onnxruntime; an
    unknown run or a run without one is a UsageError naming `argument`."""
    from mlflow.tracking import MlflowClient

    from bench.force_model import _no_artifact_progress_bars

    known_run(run_id, argument=argument)
    client = MlflowClient()
    name = artifact_path("onnx")
    if name not in {a.path for a in client.list_artifacts(run_id, EXPORT_DIR)}:
        raise UsageError(
            f"{argument} {run_id}: the run has no exported ONNX model; make one with "
            f"`bench export {run_id} --format onnx`"
        )
    with tempfile.TemporaryDirectory(prefix="bench-onnx-") as tmp, _no_artifact_progress_bars():
        local = client.download_artifacts(run_id, name, tmp)
        # The session reads the whole file (weights inside) as it starts.
        return OnnxForceModel(local, threads=threads, uri=f"runs:/{run_id}/{name}",
                              argument=argument)  # fmt: skip


__all__ = [
    "EXPORT_DIR",
    "FORMATS",
    "ExportedProgramModel",
    "OnnxForceModel",
    "artifact_path",
    "check_clips",
    "first_line",
    "load_exported",
    "onnx_for_run",
]
