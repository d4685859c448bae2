"""`bench register` and `bench predict`: a trained run's force model on new frames.

`bench register RUN_ID --name NAME` puts the run's logged pyfunc model (`force_model`, see
`bench.force_model`) into the MLflow model registry. `bench predict` writes the force trace of
a video or a dataset folder (`bench.serving.predict`), or streams one force per frame as the
frames arrive (`--stream`, `bench.serving.stream`). A mistake in the arguments exits 2 with
one line naming the argument (`reports_usage_errors`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bench.commands import reports_usage_errors
from bench.commands.arguments import frame_rate, non_negative_int, positive_float, positive_int
from bench.serving.models import UsageError, logged_model_uri
from bench.serving.predict import (
    dataset_trace,
    load_engine,
    plot_force_trace,
    stream_predictor,
    stream_source,
    video_trace,
)
from bench.serving.video import short_video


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
    frames.add_argument("--camera", type=non_negative_int, metavar="INDEX",
                        help="--stream: an OpenCV camera index (0 is the first camera)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("trace.csv"),
                   help="trace CSV (default trace.csv here); the PNG goes beside it")  # fmt: skip
    p.add_argument("--batch-size", type=positive_int, default=32, help="clips per forward pass")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--allow-short", action="store_true",
                   help="--video: use a file that gives fewer frames than its container "
                   "declares (truncated), with a warning")  # fmt: skip
    p.add_argument("--allow-gaps", action="store_true",
                   help="--data: accept frames without labels (and labels without frames)")  # fmt: skip
    p.add_argument("--engine", choices=("torch", "onnxruntime"), default="torch",
                   help="torch: the run's pyfunc model in eager PyTorch; onnxruntime: the "
                   "run's exported ONNX model (`bench export RUN --format onnx`), or "
                   "--model-uri FILE.onnx")  # fmt: skip
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads of the engine (default: the library's own)")  # fmt: skip
    _add_stream_arguments(p)
    p.set_defaults(func=_cmd_predict)


def _add_stream_arguments(p) -> None:
    """`bench predict`'s streaming options (`bench.serving.stream`)."""
    live = p.add_argument_group(
        "streaming",
        "one force per frame as frames arrive (bench.serving.stream): --video or --camera",
    )
    live.add_argument("--stream", action="store_true",
                      help="read frames one by one, emit each frame's force as soon as its "
                      "window is full, report the latency")  # fmt: skip
    live.add_argument("--realtime", action="store_true",
                      help="--video: release frames at the video's frame rate, as a camera")  # fmt: skip
    live.add_argument("--fps", type=frame_rate, default=None,
                      help="--realtime: the rate to pace at (default: the video's own)")  # fmt: skip
    live.add_argument("--every", type=positive_int, default=1, metavar="K",
                      help="compute every K-th frame only (the others are 'skipped')")  # fmt: skip
    live.add_argument("--full-window", action="store_true",
                      help="run the whole window per frame even where the model has an "
                      "incremental path (frame encoder + temporal head)")  # fmt: skip
    live.add_argument("--queue", type=positive_int, default=64,
                      help="frames waiting between capture and model before the oldest is "
                      "lost (default 64)")  # fmt: skip
    live.add_argument("--stall-timeout", type=positive_float, default=5.0, metavar="S",
                      help="give up when no frame arrives for S seconds (default 5)")  # fmt: skip
    live.add_argument("--log", action="store_true",
                      help="record the stream as an MLflow run (experiment visforce-stream): "
                      "latency percentiles, frame counts, the CSV")  # fmt: skip


@reports_usage_errors()
def _cmd_register(args: argparse.Namespace) -> int:
    """`bench register RUN_ID --name NAME`: a new version of NAME from the run's model."""
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = logged_model_uri(args.run_id, purpose="to register")
    try:
        version = mlflow.register_model(uri, args.name)
    except MlflowException as err:
        raise UsageError(f"--name {args.name!r}: cannot register ({err.message})") from err
    print(f"registered {version.name} version {version.version} "
          f"(models:/{version.name}/{version.version}) from run {args.run_id}")  # fmt: skip
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    """`bench predict`: load, trace, write, report speed (and accuracy with labels)."""
    if args.stream or args.camera is not None:
        return _cmd_stream(args)
    return _trace(args)


@reports_usage_errors(ValueError)
def _trace(args: argparse.Namespace) -> int:
    model = load_engine(args)
    start = time.perf_counter()
    warning = None
    if args.video is not None:
        trace, warning = video_trace(model, args.video, args.batch_size,
                                     allow_short=args.allow_short)  # fmt: skip
    else:
        trace = dataset_trace(model, args.data, args.batch_size, args.allow_gaps)
    seconds = time.perf_counter() - start
    png = _write_trace(trace, args.out, title=f"{model.uri}: {args.video or args.data}")
    if warning:
        print(warning, file=sys.stderr)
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
    from bench.recipe.evaluate import regression_metrics

    if "force_true" not in trace or not np.isfinite(trace["force_true"]).all():
        return
    metrics = regression_metrics(trace["force_true"], trace["force"])
    print(f"against the labels: RMSE {metrics['rmse']:.4f} N, R2 {metrics['r2']:.4f} "
          f"({len(trace)} frames)")  # fmt: skip


@reports_usage_errors(ValueError)
def _cmd_stream(args: argparse.Namespace) -> int:
    """`bench predict --stream`: one force per frame as it arrives, with its latency."""
    from bench.serving.stream import StreamError, run_stream

    if not args.stream:
        raise UsageError("--camera: needs --stream (a camera has no end to trace)")
    model = load_engine(args)
    source = stream_source(args, model.image_size)
    predictor, path = stream_predictor(model, full_window=args.full_window)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.open("w").close()
    except OSError as err:
        raise UsageError(f"--out {args.out}: cannot be written ({err.strerror or err})") from err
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
    if args.video is not None:
        try:
            warning = short_video(args.video, report.frames_read, allow_short=args.allow_short)
        except UsageError:
            args.out.unlink(missing_ok=True)  # a trace of half a file is no trace of it
            raise
        if warning:
            print(warning, file=sys.stderr)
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

    from bench.store.tracking import experiment_id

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
