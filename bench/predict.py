"""`bench register` and `bench predict`: a trained run's force model on new frames.

`bench register RUN_ID --name NAME` puts the run's logged pyfunc model (`force_model`, see
`bench.force_model`) into the MLflow model registry. `bench predict` loads that model (from a
run or from the registry), decodes frames exactly as the frame cache does (OpenCV BGR ->
INTER_AREA resize to the run's resolution -> RGB, `bench.data.cache.decode_frame`), slides
the model's window over them in order and writes the force trace in newtons:

    frames (a video, or every condition of a dataset folder)
      -> one window ending at each frame with window-1 frames before it (never across a
         condition change or a gap in the frame numbers)
      -> batches of clips -> the model -> trace.csv (frame, time, force [, condition,
         force_true]) and trace.png beside it.

Mistakes in the arguments (an unknown run, a run without a logged model, a video that does
not open or is shorter than the window, a bad dataset) exit with status 2 and a message that
names the argument. Heavy imports (MLflow, torch, OpenCV) happen inside the commands, so
`bench --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

#: Frame rate of the real dataset (docs/architecture.md "Data"), for folders without meta.json.
DATASET_FPS = 120.0


class UsageError(Exception):
    """A command-line argument that cannot be honoured; the message names the argument."""


# --------------------------------------------------------------------------- the logged model


def logged_model_uri(
    run_id: str, *, argument: str = "RUN_ID", purpose: str = "to predict with"
) -> str:
    """`models:/<model id>` of the force model that run `run_id` logged, or a UsageError
    naming `argument`: an unknown run, a run that did not finish (its state and
    `bench.error`), or a FINISHED run from before force models were logged."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from bench.force_model import MODEL_NAME
    from bench.tracking import open_store

    uri = open_store()
    client = MlflowClient()
    try:
        run = client.get_run(run_id)
    except MlflowException as err:
        raise UsageError(f"{argument} {run_id!r}: no such MLflow run in {uri}") from err
    if run.info.status != "FINISHED":
        raise UsageError(f"{argument}: {_unfinished(run)}: only a FINISHED run "
                         f"has a model {purpose}")  # fmt: skip
    outputs = run.outputs.model_outputs if run.outputs else []
    for output in outputs or []:
        model = client.get_logged_model(output.model_id)
        if model.name == MODEL_NAME:
            return f"models:/{model.model_id}"
    raise UsageError(
        f"{argument} {run_id!r}: the run has no logged {MODEL_NAME!r} model (a run logged "
        "before bench.force_model existed has only model/state_dict.pt); train it again "
        "with `bench run ... --force`"
    )


def _unfinished(run) -> str:
    """`run X is FAILED (bench.error: ...)`: the state of a run that did not finish and,
    when it has one, the first line of its error (a traceback's last line is kept short)."""
    error = run.data.tags.get("bench.error", "").strip()
    shown = error.splitlines()[0] if error else ""
    if len(shown) > 200:
        shown = shown[:197] + "..."
    why = f" (bench.error: {shown})" if shown else ""
    return f"run {run.info.run_id} is {run.info.status}{why}"


@dataclass
class LoadedModel:
    """A pyfunc force model and the clip size its signature takes."""

    pyfunc: object
    uri: str
    window: int
    image_size: int

    def predict(self, clips: np.ndarray) -> np.ndarray:
        return np.asarray(self.pyfunc.predict(clips), dtype=np.float64).reshape(-1)


def load_model(uri: str, device: str, *, argument: str) -> LoadedModel:
    """Load a pyfunc force model; window and resolution come from its input signature
    (uint8 `(-1, 3, T, S, S)`). A URI that does not load is a UsageError naming `argument`."""
    import mlflow
    from mlflow.exceptions import MlflowException

    from bench.tracking import open_store

    open_store()
    try:
        model = mlflow.pyfunc.load_model(uri, model_config={"device": device})
    except (MlflowException, OSError) as err:
        raise UsageError(f"{argument} {uri}: cannot be loaded ({err})") from err
    schema = model.metadata.get_input_schema()
    shape = tuple(schema.inputs[0].shape) if schema is not None and schema.inputs else ()
    if len(shape) != 5 or shape[1] != 3 or shape[3] != shape[4]:
        raise UsageError(
            f"{argument} {uri}: not a force model (expected an input signature of uint8 "
            f"clips (-1, 3, T, S, S), got {shape or 'none'})"
        )
    return LoadedModel(model, uri, window=int(shape[2]), image_size=int(shape[3]))


# --------------------------------------------------------------------------- frames


def to_model_frame(bgr: np.ndarray, image_size: int) -> np.ndarray:
    """One decoded BGR image as the frame cache stores it: INTER_AREA-resized to
    image_size x image_size (when it is not already), RGB uint8 (`decode_frame`)."""
    import cv2

    if bgr.shape[:2] != (image_size, image_size):
        bgr = cv2.resize(bgr, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def open_video(path: Path, image_size: int) -> tuple[Iterator[np.ndarray], float]:
    """(the frames of a video file as the cache would hold them, its frame rate or NaN)."""
    import cv2

    if not path.is_file():
        raise UsageError(f"--video {path}: no such file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise UsageError(f"--video {path}: cannot be opened as a video")
    return read_frames(capture, image_size), capture_fps(capture)


def read_frames(capture, image_size: int) -> Iterator[np.ndarray]:
    """The frames of an opened `cv2.VideoCapture` as the cache would hold them, until it
    gives no more; the capture is released at the end."""
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                return
            yield to_model_frame(bgr, image_size)
    finally:
        capture.release()


def capture_fps(capture) -> float:
    """The frame rate an opened `cv2.VideoCapture` reports, or NaN when it reports none."""
    import cv2

    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
    return fps if fps > 0 else float("nan")


def dataset_segments(path: Path, *, allow_gaps: bool) -> tuple[pd.DataFrame, list[np.ndarray]]:
    """(the frames table of a dataset folder, the rows of each segment: one condition with
    consecutive frame numbers, so no window crosses a condition change or a gap)."""
    from bench.data.layout import DatasetError, load_dataset
    from bench.data.windows import segment_ids

    try:
        frames = load_dataset(path, allow_gaps=allow_gaps).frames
    except (DatasetError, OSError) as err:
        raise UsageError(f"--data {path}: {err}") from err
    if frames.empty:
        raise UsageError(f"--data {path}: the dataset has no frames")
    segment = segment_ids(frames)
    starts = np.flatnonzero(np.r_[True, segment[1:] != segment[:-1]])
    return frames, np.split(np.arange(len(frames)), starts[1:])


def decode_rows(frames: pd.DataFrame, rows: np.ndarray, image_size: int) -> Iterator[np.ndarray]:
    """The frames of `rows`, decoded by the cache's own `decode_frame`, in order."""
    from bench.data.cache import decode_frame

    for path in frames["path"].to_numpy()[rows]:
        image = decode_frame(str(path), image_size)
        if image is None:
            raise UsageError(f"--data: frame {path} cannot be read or does not decode")
        yield image


def dataset_fps(path: Path) -> float:
    """The frame rate in the synthetic dataset's meta.json, else the real dataset's 120."""
    try:
        return float(json.loads((path / "meta.json").read_text())["spec"]["fps"])
    except (OSError, ValueError, KeyError, TypeError):
        return DATASET_FPS


# --------------------------------------------------------------------------- the window


def slide(
    frames: Iterable[np.ndarray],
    window: int,
    batch_size: int,
    predict: Callable[[np.ndarray], np.ndarray],
) -> Iterator[tuple[int, float]]:
    """(frame index, force) of every frame with window-1 frames before it, in order.

    Frames are kept only as long as a window needs them (window-1 + batch_size at a time),
    so a long video never sits in memory whole. Each batch is one (k, T, S, S, 3) array,
    handed over as its (k, 3, T, S, S) view: the layout of the training loader's clips.
    """
    buffer: list[np.ndarray] = []
    first = 0  # index of buffer[0]
    for frame in frames:
        buffer.append(frame)
        if len(buffer) == window - 1 + batch_size:
            yield from _predict_buffer(buffer, first, window, predict)
            del buffer[:batch_size]
            first += batch_size
    if len(buffer) >= window:
        yield from _predict_buffer(buffer, first, window, predict)


def _predict_buffer(buffer, first, window, predict) -> Iterator[tuple[int, float]]:
    stack = np.stack(buffer)  # (n, S, S, 3)
    k = len(stack) - window + 1
    clips = np.empty((k, window, *stack.shape[1:]), dtype=np.uint8)
    for j in range(k):
        clips[j] = stack[j : j + window]
    forces = predict(clips.transpose(0, 4, 1, 2, 3))
    for j in range(k):
        yield first + j + window - 1, float(forces[j])


# --------------------------------------------------------------------------- traces


def video_trace(model: LoadedModel, path: Path, batch_size: int) -> pd.DataFrame:
    """frame, time, force over a video: one row per frame from frame window-1 on."""
    frames, fps = open_video(path, model.image_size)
    rows = list(slide(frames, model.window, batch_size, model.predict))
    if not rows:
        raise UsageError(
            f"--video {path}: has fewer frames than the model's window of {model.window} "
            "(or none that decode)"
        )
    index = np.array([r[0] for r in rows], dtype=np.int64)
    return pd.DataFrame({"frame": index, "time": index / fps, "force": [r[1] for r in rows]})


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
    stretch per condition; matplotlib's object API on the Agg canvas, as `bench.figures`."""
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


# --------------------------------------------------------------------------- commands


def register(subparsers) -> None:
    r = subparsers.add_parser(
        "register",
        help="register a run's force model in the MLflow model registry",
        description="Register the pyfunc force model that a `bench run` logged (force_model) "
        "as a new version of a registered model; prints the name and version.",
    )
    r.add_argument("run_id", metavar="RUN_ID", help="the MLflow run that logged the model")
    r.add_argument("--name", required=True, help="registered model name (created if new)")
    r.set_defaults(func=_cmd_register)

    p = subparsers.add_parser(
        "predict",
        help="force trace (newtons) of a video or a dataset with a trained model",
        description="Slide a trained model's window over the frames of a video or of every "
        "condition of a dataset folder and write the force trace in newtons (CSV and a PNG "
        "beside it). With a labelled dataset, also prints RMSE and R2 in newtons.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", metavar="RUN_ID", help="the run whose logged model to use")
    source.add_argument("--model-uri", help="a model URI, e.g. models:/NAME/VERSION")
    frames = p.add_mutually_exclusive_group(required=True)
    frames.add_argument("--video", type=Path, help="a video file (anything OpenCV opens)")
    frames.add_argument("--data", type=Path, help="a dataset folder (the dataset layout)")
    frames.add_argument("--camera", type=int, metavar="INDEX",
                        help="--stream: an OpenCV camera index (0 is the first camera)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("trace.csv"),
                   help="trace CSV (default trace.csv here); the PNG goes beside it")  # fmt: skip
    p.add_argument("--batch-size", type=int, default=32, help="clips per forward pass")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--allow-gaps", action="store_true",
                   help="--data: accept frames without labels (and labels without frames)")  # fmt: skip
    p.add_argument("--engine", choices=("torch", "onnxruntime"), default="torch",
                   help="torch: the run's pyfunc model in eager PyTorch; onnxruntime: the "
                   "run's exported ONNX model (`bench export RUN --format onnx`), or "
                   "--model-uri FILE.onnx")  # fmt: skip
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads of the engine (default: the library's own)")  # fmt: skip
    _add_stream_arguments(p)
    p.set_defaults(func=_cmd_predict)


def _add_stream_arguments(p) -> None:
    """`bench predict`'s streaming options (`bench.stream`)."""
    live = p.add_argument_group(
        "streaming", "one force per frame as frames arrive (bench.stream): --video or --camera"
    )
    live.add_argument("--stream", action="store_true",
                      help="read frames one by one, emit each frame's force as soon as its "
                      "window is full, report the latency")  # fmt: skip
    live.add_argument("--realtime", action="store_true",
                      help="--video: release frames at the video's frame rate, as a camera")  # fmt: skip
    live.add_argument("--fps", type=float, default=None,
                      help="--realtime: the rate to pace at (default: the video's own)")  # fmt: skip
    live.add_argument("--every", type=int, default=1, metavar="K",
                      help="compute every K-th frame only (the others are 'skipped')")  # fmt: skip
    live.add_argument("--full-window", action="store_true",
                      help="run the whole window per frame even where the model has an "
                      "incremental path (frame encoder + temporal head)")  # fmt: skip
    live.add_argument("--queue", type=int, default=64,
                      help="frames waiting between capture and model before the oldest is "
                      "lost (default 64)")  # fmt: skip
    live.add_argument("--stall-timeout", type=float, default=5.0, metavar="S",
                      help="give up when no frame arrives for S seconds (default 5)")  # fmt: skip
    live.add_argument("--log", action="store_true",
                      help="record the stream as an MLflow run (experiment visforce-stream): "
                      "latency percentiles, frame counts, the CSV")  # fmt: skip


def _cmd_register(args: argparse.Namespace) -> int:
    """`bench register RUN_ID --name NAME`: a new version of NAME from the run's model."""
    import mlflow
    from mlflow.exceptions import MlflowException

    try:
        uri = logged_model_uri(args.run_id, purpose="to register")
        try:
            version = mlflow.register_model(uri, args.name)
        except MlflowException as err:
            raise UsageError(f"--name {args.name!r}: cannot register ({err.message})") from err
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"registered {version.name} version {version.version} "
          f"(models:/{version.name}/{version.version}) from run {args.run_id}")  # fmt: skip
    return 0


def load_engine(args: argparse.Namespace):
    """The model `--run` / `--model-uri` names, on `--engine`: a `LoadedModel` (torch), or
    an exported model (`bench.export`: an ONNX Runtime session, or a .pt2 program) with the
    same `window`, `image_size` and `predict(clips)`."""
    if args.threads is not None:
        if args.threads < 1:
            raise UsageError(f"--threads: expected a positive integer, got {args.threads}")
    exported = args.model_uri is not None and Path(args.model_uri).suffix in (".onnx", ".pt2")
    if exported:
        from bench.export import load_exported

        if args.engine == "onnxruntime" and Path(args.model_uri).suffix != ".onnx":
            raise UsageError(f"--engine onnxruntime: --model-uri {args.model_uri} is not .onnx")
        if args.threads is not None:
            _torch_threads(args.threads)
        return load_exported(Path(args.model_uri), threads=args.threads, argument="--model-uri")
    if args.engine == "onnxruntime":
        if args.run is None:
            raise UsageError("--engine onnxruntime: takes --run RUN_ID (its exported ONNX "
                             "model) or --model-uri FILE.onnx")  # fmt: skip
        from bench.export import onnx_for_run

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


def _cmd_predict(args: argparse.Namespace) -> int:
    """`bench predict`: load, trace, write, report speed (and accuracy with labels)."""
    if args.stream or args.camera is not None:
        return _cmd_stream(args)
    try:
        if args.batch_size < 1:
            raise UsageError(f"--batch-size: expected a positive integer, got {args.batch_size}")
        model = load_engine(args)
        start = time.perf_counter()
        if args.video is not None:
            trace = video_trace(model, args.video, args.batch_size)
        else:
            trace = dataset_trace(model, args.data, args.batch_size, args.allow_gaps)
        seconds = time.perf_counter() - start
        png = _write_trace(trace, args.out, title=f"{model.uri}: {args.video or args.data}")
    except (UsageError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyError as err:  # a model of a plug-in that is not loaded in this process
        print(f"error: {err.args[0]} (load a model of your own with --model-file or its "
              "entry point)", file=sys.stderr)  # fmt: skip
        return 2
    print(f"{len(trace)} frames predicted in {seconds:.2f} s: "
          f"{len(trace) / max(seconds, 1e-9):.1f} frames/s (decoding included)")  # fmt: skip
    _report_accuracy(trace)
    print(f"wrote {args.out} and {png}")
    return 0


def _write_trace(trace: pd.DataFrame, out: Path, *, title: str) -> Path:
    """The trace as CSV at `out` and its plot beside it (same name, .png)."""
    png = out.with_suffix(".png")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        trace.to_csv(out, index=False)
        plot_force_trace(trace, png, title=title)
    except OSError as err:
        raise UsageError(f"--out {out}: cannot be written ({err.strerror or err})") from err
    return png


def _report_accuracy(trace: pd.DataFrame) -> None:
    """RMSE and R2 in newtons against the labels, when the trace has them."""
    from bench.evaluate import regression_metrics

    if "force_true" not in trace or not np.isfinite(trace["force_true"]).all():
        return
    metrics = regression_metrics(trace["force_true"], trace["force"])
    print(f"against the labels: RMSE {metrics['rmse']:.4f} N, R2 {metrics['r2']:.4f} "
          f"({len(trace)} frames)")  # fmt: skip


# --------------------------------------------------------------------------- streaming


def stream_source(args: argparse.Namespace, image_size: int):
    """The `bench.stream.Source` of `--video` (paced with `--realtime`) or `--camera`."""
    import cv2

    from bench.stream import Source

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
    encoder/head split (`bench.incremental`) and `--full-window` is not given, else the
    whole window per force (`WindowPredictor`). Returns (predictor, path name)."""
    from bench.incremental import IncrementalForce, incremental_parts
    from bench.stream import WindowPredictor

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


def _cmd_stream(args: argparse.Namespace) -> int:
    """`bench predict --stream`: one force per frame as it arrives, with its latency."""
    from bench.stream import StreamError, run_stream

    try:
        if not args.stream:
            raise UsageError("--camera: needs --stream (a camera has no end to trace)")
        if args.every < 1:
            raise UsageError(f"--every: expected a positive integer, got {args.every}")
        if args.queue < 1:
            raise UsageError(f"--queue: expected a positive integer, got {args.queue}")
        if not args.stall_timeout > 0:
            raise UsageError(f"--stall-timeout: expected seconds > 0, got {args.stall_timeout}")
        model = load_engine(args)
        source = stream_source(args, model.image_size)
        predictor, path = stream_predictor(model, full_window=args.full_window)
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.open("w").close()
        except OSError as err:
            raise UsageError(
                f"--out {args.out}: cannot be written ({err.strerror or err})"
            ) from err
        every = f", every {args.every} frames" if args.every > 1 else ""
        pace = f", paced at {source.realtime_fps:.1f} fps" if source.realtime_fps else ""
        print(f"streaming {source.name} through {model.uri} ({args.engine}, {path}, window "
              f"{model.window}{every}{pace})")  # fmt: skip
        try:
            report = run_stream(source, predictor, out=args.out, every=args.every,
                                queue_size=args.queue, stall_timeout=args.stall_timeout,
                                live=sys.stderr.isatty())  # fmt: skip
        except StreamError as err:
            raise UsageError(f"{err}; {args.out} holds every frame emitted before") from err
    except (UsageError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyError as err:  # a model of a plug-in that is not loaded in this process
        print(f"error: {err.args[0]} (load a model of your own with --model-file or its "
              "entry point)", file=sys.stderr)  # fmt: skip
        return 2
    summary = report.summary()
    if report.interrupted:
        print(f"stopped by Ctrl-C after {report.wall_s:.1f} s")
    print(_stream_summary(summary))
    print(f"wrote {args.out}")
    if args.log:
        run_id = _log_stream(args, model, source, path, summary)
        print(f"logged the stream as MLflow run {run_id} (experiment {STREAM_EXPERIMENT})")
    return 0


#: The MLflow experiment `bench predict --stream --log` records its streams in.
STREAM_EXPERIMENT = "visforce-stream"


def _stream_summary(summary: dict[str, float]) -> str:
    return (
        f"latency p50 {summary['latency_p50_ms']:.1f} ms, p95 {summary['latency_p95_ms']:.1f} "
        f"ms, p99 {summary['latency_p99_ms']:.1f} ms (max {summary['latency_max_ms']:.1f}); "
        f"{summary['frames_read']:.0f} frames read, {summary['frames_computed']:.0f} computed, "
        f"{summary['frames_dropped']:.0f} dropped, {summary['frames_lost']:.0f} lost, "
        f"{summary['frames_skipped']:.0f} skipped; sustained {summary['sustained_fps']:.1f} "
        "forces/s"
    )


def _log_stream(args, model, source, path: str, summary: dict[str, float]) -> str:
    """One MLflow run in STREAM_EXPERIMENT: the stream's settings, its figures, its CSV."""
    import mlflow

    from bench.tracking import experiment_id

    with mlflow.start_run(experiment_id=experiment_id(STREAM_EXPERIMENT),
                          run_name=f"stream {source.name}") as run:  # fmt: skip
        mlflow.log_params({
            "model_uri": model.uri, "source": source.name, "engine": args.engine,
            "path": path, "window": model.window, "image_size": model.image_size,
            "every": args.every, "realtime": args.realtime,
            "pace_fps": source.realtime_fps or "", "queue": args.queue,
            "threads": args.threads or "default",
        })  # fmt: skip
        if args.run is not None:
            mlflow.set_tag("bench.source_run", args.run)
        mlflow.log_metrics({k: v for k, v in summary.items() if np.isfinite(v)})
        mlflow.log_artifact(str(args.out))
        return run.info.run_id


__all__ = ["UsageError", "dataset_trace", "load_engine", "logged_model_uri", "slide",
           "stream_predictor", "stream_source", "video_trace"]  # fmt: skip
