"""A trained run's force model on new frames: the force trace of a video or a dataset.

`bench predict` (`bench.commands.predict`) loads a run's logged model (from a run or from the
registry, `bench.serving.models`) or its export (`bench.serving.engines`), decodes frames exactly as the frame cache does (OpenCV BGR ->
INTER_AREA resize to the run's resolution -> RGB, `bench.data.cache.decode_frame`), slides
the model's window over them in order and writes the force trace in newtons:

    frames (a video, or every condition of a dataset folder)
      -> one window ending at each frame with window-1 frames before it (never across a
         condition change or a gap in the frame numbers)
      -> batches of clips -> the model -> trace.csv (frame, time, force [, condition,
         force_true]) and trace.png beside it.

Mistakes in the arguments (an unknown run, a run without a logged model, a video that does
not open or is shorter than the window, a bad dataset) raise a `UsageError` that names the
argument. Heavy imports (MLflow, torch, OpenCV) happen inside the functions.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from bench.serving.models import LoadedModel, UsageError, load_model, logged_model_uri
from bench.serving.video import (
    capture_fps,
    dataset_fps,
    dataset_segments,
    decode_rows,
    open_video,
    read_frames,
    short_video,
    slide,
)


def load_engine(args: argparse.Namespace):
    """The model `--run` / `--model-uri` names, on `--engine`: a `LoadedModel` (torch), or
    an exported model (`bench.serving.export`: an ONNX Runtime session, or a .pt2 program) with the
    same `window`, `image_size` and `predict(clips)`."""
    exported = args.model_uri is not None and Path(args.model_uri).suffix in (".onnx", ".pt2")
    if exported:
        from bench.serving.engines import load_exported

        if args.engine == "onnxruntime" and Path(args.model_uri).suffix != ".onnx":
            raise UsageError(f"--engine onnxruntime: --model-uri {args.model_uri} is not .onnx")
        if args.threads is not None:
            _torch_threads(args.threads)
        return load_exported(Path(args.model_uri), threads=args.threads, argument="--model-uri")
    if args.engine == "onnxruntime":
        if args.run is None:
            raise UsageError("--engine onnxruntime: takes --run RUN_ID (its exported ONNX "
                             "model) or --model-uri FILE.onnx")  # fmt: skip
        from bench.serving.engines import onnx_for_run

        return onnx_for_run(args.run, threads=args.threads, argument="--run")
    if args.threads is not None:
        _torch_threads(args.threads)
    if args.run is not None:
        return load_model(logged_model_uri(args.run, argument="--run"), args.device,
                          argument="--run")  # fmt: skip
    return load_model(args.model_uri, args.device, argument="--model-uri")


def _torch_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


# --------------------------------------------------------------------------- traces


def video_trace(
    model: LoadedModel, path: Path, batch_size: int, *, allow_short: bool = False
) -> tuple[pd.DataFrame, str | None]:
    """(frame, time, force over a video: one row per frame from frame window-1 on; the
    warning of `short_video` when the file gave fewer frames than it declares)."""
    frames, fps = open_video(path, model.image_size)
    counted = _Counted(frames)
    rows = list(slide(counted, model.window, batch_size, model.predict))
    warning = short_video(path, counted.count, allow_short=allow_short)
    if not rows:
        raise UsageError(
            f"--video {path}: has fewer frames than the model's window of {model.window} "
            "(or none that decode)"
        )
    index = np.array([r[0] for r in rows], dtype=np.int64)
    trace = pd.DataFrame({"frame": index, "time": index / fps, "force": [r[1] for r in rows]})
    return trace, warning


class _Counted:
    """The frames of an iterator, counted as they pass."""

    def __init__(self, frames) -> None:
        self.frames, self.count = frames, 0

    def __iter__(self):
        for frame in self.frames:
            self.count += 1
            yield frame


def dataset_trace(model: LoadedModel, path: Path, batch_size: int, allow_gaps: bool):
    """condition, frame, time, force, force_true over every segment of a dataset folder."""
    frames, segments = dataset_segments(path, allow_gaps=allow_gaps)
    fps = dataset_fps(path)
    parts = []
    for rows in segments:
        decoded = decode_rows(frames, rows, model.image_size)
        found = list(slide(decoded, model.window, batch_size, model.predict))
        if not found:
            continue  # a segment shorter than the window has no full window
        at = rows[[i for i, _ in found]]
        part = frames.loc[at, ["condition", "frame"]].reset_index(drop=True)
        part["time"] = part["frame"] / fps
        part["force"] = [force for _, force in found]
        part["force_true"] = frames["force"].to_numpy()[at]
        parts.append(part)
    if not parts:
        raise UsageError(
            f"--data {path}: no condition has as many consecutive frames as the model's "
            f"window of {model.window}"
        )
    return pd.concat(parts, ignore_index=True)


def plot_force_trace(trace: pd.DataFrame, path: Path, *, title: str) -> Path:
    """Predicted (and true, when known) force in newtons over the trace's frames, one
    stretch per condition; matplotlib's object API on the Agg canvas, as `bench.lifecycle.figures`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(9.0, 3.6), layout="constrained")
    axes = figure.add_subplot()
    x = np.arange(len(trace))
    if "force_true" in trace:
        axes.plot(x, trace["force_true"], color="black", linewidth=1.2, label="measured")
    axes.plot(x, trace["force"], color="tab:red", linewidth=1.0, label="predicted")
    if "condition" in trace:
        starts = np.flatnonzero(trace["condition"].ne(trace["condition"].shift()).to_numpy())
        for start in starts[1:]:
            axes.axvline(start - 0.5, color="grey", linewidth=0.5, alpha=0.6)
    axes.set_xlabel("predicted frame (in order" + (", conditions one after another)"
                    if "condition" in trace else ")"))  # fmt: skip
    axes.set_ylabel("force (N)")
    axes.set_title(title, fontsize="medium")
    axes.grid(alpha=0.3)
    axes.legend()
    FigureCanvasAgg(figure)
    figure.savefig(path, format="png", dpi=120)
    return path


__all__ = ["UsageError", "dataset_trace", "load_engine", "logged_model_uri", "slide",
           "stream_predictor", "stream_source", "video_trace"]  # fmt: skip


# --------------------------------------------------------------------------- streaming


def stream_source(args: argparse.Namespace, image_size: int):
    """The `bench.serving.stream.Source` of `--video` (paced with `--realtime`) or `--camera`."""
    import cv2

    from bench.serving.stream import Source

    if args.data is not None:
        raise UsageError("--stream: reads --video or --camera, not --data (a dataset has no "
                         "capture clock; `bench predict --data` traces it whole)")  # fmt: skip
    if args.camera is not None:
        if args.realtime:
            raise UsageError("--realtime: paces a --video; a camera keeps its own rate")
        capture = cv2.VideoCapture(args.camera)
        if not capture.isOpened():
            raise UsageError(f"--camera {args.camera}: cannot be opened (no such camera, or "
                             "it is in use)")  # fmt: skip
        return Source(read_frames(capture, image_size), paced=True,
                      name=f"--camera {args.camera}", fps=capture_fps(capture))  # fmt: skip
    frames, fps = open_video(args.video, image_size)
    rate = None
    if args.realtime:
        rate = args.fps if args.fps is not None else fps
        if not rate or not np.isfinite(rate) or rate <= 0:
            raise UsageError(f"--realtime: {args.video} has no frame rate; give one with --fps")
    elif args.fps is not None:
        raise UsageError("--fps: paces a --video with --realtime")
    return Source(frames, paced=args.realtime, name=f"--video {args.video}", fps=fps,
                  realtime_fps=rate)  # fmt: skip


def stream_predictor(model, *, full_window: bool):
    """`IncrementalForce` where the model is a torch force model whose network has an
    encoder/head split (`bench.serving.incremental`) and `--full-window` is not given, else the
    whole window per force (`WindowPredictor`). Returns (predictor, path name)."""
    from bench.serving.incremental import IncrementalForce, incremental_parts
    from bench.serving.stream import WindowPredictor

    force_model = None
    if isinstance(model, LoadedModel):
        unwrap = getattr(model.pyfunc, "unwrap_python_model", None)
        force_model = unwrap() if unwrap is not None else None
    if force_model is not None and not full_window:
        parts = incremental_parts(force_model.network)
        if parts is not None:
            return IncrementalForce(force_model, parts), f"incremental ({parts.source})"
    predict = force_model.predict_newtons if force_model is not None else model.predict
    return WindowPredictor(predict, model.window), "full window"


__all__ = ["dataset_trace", "load_engine", "plot_force_trace", "stream_predictor",
           "stream_source", "video_trace"]  # fmt: skip
