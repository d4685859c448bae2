"""`bench register` and `bench predict` on a smoke run: the logged pyfunc model predicts a
video frame by frame and reproduces the run's own test predictions from the dataset."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import cv2
import mlflow
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.data.layout import load_dataset
from bench.force_model import MODEL_NAME
from bench.lifecycle import harness
from bench.recipe.prepare import prepare_data

pytestmark = pytest.mark.slow

REGISTERED = "tdl-smoke-force"


@pytest.fixture(scope="module")
def smoke(module_trained_store):
    """The smoke run of tdl_simplified (Table 1 (h)) in a copy of the trained smoke store,
    found there by its configuration, registered as REGISTERED."""
    root = module_trained_store
    config = harness.resolve_config("tdl_simplified", profile="smoke")
    outcome = harness.run(config, progress=False)
    assert outcome.status == "FINISHED"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["register", outcome.run_id, "--name", REGISTERED])
    return {
        "root": root,
        "config": config,
        "run_id": outcome.run_id,
        "register": (code, out.getvalue()),
        "dataset": prepare_data(config, progress=False).path,
    }


def _write_video(path, n_frames: int, size: int = 64) -> None:
    rng = np.random.default_rng(0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (size, size))
    assert writer.isOpened()
    for _ in range(n_frames):
        writer.write(rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    writer.release()


def test_run_logs_a_registrable_force_model_with_a_signature(smoke):
    client = MlflowClient()
    run = client.get_run(smoke["run_id"])
    (output,) = run.outputs.model_outputs
    logged = client.get_logged_model(output.model_id)
    assert logged.name == MODEL_NAME and logged.source_run_id == smoke["run_id"]
    info = mlflow.models.get_model_info(f"models:/{logged.model_id}")
    window, size = smoke["config"].window, smoke["config"].image_size
    (clips,) = info.signature.inputs.inputs
    assert clips.type == np.dtype(np.uint8) and clips.shape == (-1, 3, window, size, size)
    (force,) = info.signature.outputs.inputs
    assert force.type == np.dtype(np.float64) and force.shape == (-1,)
    assert info.saved_input_example_info["type"] == "ndarray"
    # Self-contained: the project's packages travel with the model, without bytecode, and
    # its requirements name what they import.
    local = Path(mlflow.artifacts.download_artifacts(f"models:/{logged.model_id}"))
    for package in ("bench", "tdl", "baselines"):
        assert (local / "code" / package / "__init__.py").is_file(), package
    assert (local / "code" / "bench" / "force_model.py").is_file()
    assert not list((local / "code").rglob("__pycache__"))
    required = {line.split("==")[0] for line in (local / "requirements.txt").read_text().split()}
    assert {"mlflow", "torch", "torchvision", "numpy", "pandas"} <= required
    # The run's own artifacts are unchanged: model/state_dict.pt is still there.
    assert [a.path for a in client.list_artifacts(smoke["run_id"], "model")] == [
        "model/state_dict.pt"
    ]
    code, printed = smoke["register"]
    assert code == 0 and f"{REGISTERED} version 1" in printed
    version = client.get_model_version(REGISTERED, "1")
    assert version.run_id == smoke["run_id"]


def test_predict_video_gives_one_force_per_frame_from_the_first_full_window(
    smoke, tmp_path, capsys
):
    video, out = tmp_path / "clip.mp4", tmp_path / "trace" / "video.csv"
    _write_video(video, 40)
    code = main(["predict", "--run", smoke["run_id"], "--video", str(video), "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    trace = pd.read_csv(out)
    window = smoke["config"].window
    assert list(trace.columns) == ["frame", "time", "force"]
    assert trace["frame"].tolist() == list(range(window - 1, 40))  # 9 rows for window 32
    assert np.isfinite(trace["force"]).all() and np.isfinite(trace["time"]).all()
    assert trace["time"].to_numpy() == pytest.approx(trace["frame"].to_numpy() / 30.0, rel=1e-3)
    assert out.with_suffix(".png").stat().st_size > 0
    assert "frames/s" in printed


def test_predict_dataset_reproduces_the_runs_logged_predictions(smoke, tmp_path, capsys):
    out = tmp_path / "dataset.csv"
    code = main(["predict", "--model-uri", f"models:/{REGISTERED}/1",
                 "--data", str(smoke["dataset"]), "--out", str(out)])  # fmt: skip
    printed = capsys.readouterr().out
    assert code == 0, printed
    trace = pd.read_csv(out)
    assert list(trace.columns) == ["condition", "frame", "time", "force", "force_true"]
    logged = MlflowClient().download_artifacts(smoke["run_id"], "predictions.csv", str(tmp_path))
    expected = pd.read_csv(logged)
    both = expected.merge(trace, on=["condition", "frame"], how="left", validate="one_to_one")
    assert both["force"].notna().all(), "a test target has no prediction"
    deviation = (both["force"] - both["y_pred_newton"]).abs()
    print(f"max deviation from predictions.csv: {deviation.max():.3g} N, relative "
          f"{(deviation / both['y_pred_newton'].abs()).max():.3g}")  # fmt: skip
    np.testing.assert_allclose(both["force"], both["y_pred_newton"], rtol=1e-5, atol=1e-9)
    # The labels too (predictions.csv holds them after a round trip through float32).
    np.testing.assert_allclose(both["force_true"], both["y_true_newton"], rtol=1e-5, atol=1e-6)
    assert "RMSE" in printed and "R2" in printed
    # Every frame with window-1 frames before it in its condition, in order, nothing else.
    frames = load_dataset(smoke["dataset"]).frames
    window = smoke["config"].window
    wanted = frames.groupby("condition", sort=False)["frame"].apply(lambda f: list(f)[window - 1 :])
    found = trace.groupby("condition", sort=False)["frame"].apply(list)
    assert found.to_dict() == wanted.to_dict()


def test_arguments_that_cannot_be_honoured_exit_2_naming_them(smoke, tmp_path, capsys):
    short, broken = tmp_path / "short.mp4", tmp_path / "broken.mp4"
    _write_video(short, 10)
    broken.write_text("not a video")
    with mlflow.start_run(experiment_id=MlflowClient().get_run(smoke["run_id"]).info.experiment_id):
        bare = mlflow.active_run().info.run_id  # a run that logged no model
    cases = [
        (["predict", "--run", "0" * 32, "--video", str(short)], "--run"),
        (["predict", "--run", bare, "--video", str(short)], "no logged"),
        (["register", bare, "--name", "x"], "RUN_ID"),
        (["predict", "--run", smoke["run_id"], "--video", str(broken)], "--video"),
        (["predict", "--run", smoke["run_id"], "--video", str(tmp_path / "none.mp4")], "--video"),
        (["predict", "--run", smoke["run_id"], "--video", str(short)], "window of 32"),
        (["predict", "--model-uri", "models:/no-such-model/1", "--video", str(short)],
         "--model-uri"),
    ]  # fmt: skip
    for argv, named in cases:
        assert main([*argv, "--out", str(tmp_path / "t.csv")] if argv[0] == "predict"
                    else argv) == 2, argv  # fmt: skip
        assert named in capsys.readouterr().err, argv


# --------------------------------------------------------------------------- streaming


def test_stream_of_a_video_equals_its_batch_trace(smoke, tmp_path, capsys):
    video = tmp_path / "clip.mp4"
    _write_video(video, 40)
    batch, stream = tmp_path / "batch.csv", tmp_path / "stream.csv"
    run = smoke["run_id"]
    assert main(["predict", "--run", run, "--video", str(video), "--out", str(batch)]) == 0
    code = main(["predict", "--stream", "--run", run, "--video", str(video), "--out", str(stream)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    rows, trace = pd.read_csv(stream), pd.read_csv(batch)
    assert rows["frame"].tolist() == trace["frame"].tolist() == list(range(31, 40))
    assert (rows["status"] == "computed").all()  # not paced: every frame computed
    np.testing.assert_allclose(rows["force"], trace["force"], rtol=1e-6, atol=1e-9)
    assert "full window" in printed  # TDL has no per-frame split


def test_stream_in_realtime_emits_or_drops_every_frame_and_logs_its_latency(
    smoke, tmp_path, capsys
):
    video, out = tmp_path / "clip.mp4", tmp_path / "live.csv"
    _write_video(video, 60)  # 2 s at 30 fps
    argv = ["predict", "--stream", "--realtime", "--run", smoke["run_id"], "--video",
            str(video), "--out", str(out), "--log"]  # fmt: skip
    code = main(argv)
    printed = capsys.readouterr().out
    assert code == 0, printed
    rows = pd.read_csv(out)
    assert rows["frame"].tolist() == list(range(31, 60))
    assert set(rows["status"]) <= {"computed", "dropped"}
    computed = rows[rows["status"] == "computed"]
    assert len(computed) >= 1 and np.isfinite(computed["force"]).all()
    assert (computed["latency_ms"] >= 0).all()
    # paced at 30 fps: frame i is released ~i/30 s after the first
    assert rows["capture_s"].diff().iloc[1:].mean() == pytest.approx(1 / 30, rel=0.2)
    assert "p50" in printed and "p99" in printed and "paced at 30.0 fps" in printed
    logged = MlflowClient().search_runs(
        [mlflow.get_experiment_by_name("visforce-stream").experiment_id]
    )[0]
    assert logged.data.tags["bench.source_run"] == smoke["run_id"]
    assert logged.data.metrics["frames_computed"] == len(computed)
    assert logged.data.metrics["latency_p50_ms"] == pytest.approx(
        computed["latency_ms"].median(), rel=1e-3
    )
    assert logged.data.params["engine"] == "torch"


def test_stream_arguments_that_cannot_be_honoured_exit_2_naming_them(smoke, tmp_path, capsys):
    short, video = tmp_path / "short.mp4", tmp_path / "ok.mp4"
    _write_video(short, 10)
    _write_video(video, 40)
    run = smoke["run_id"]
    cases = [
        (["--stream", "--camera", "99"], "--camera 99: cannot be opened"),
        (["--camera", "0"], "--camera: needs --stream"),
        (["--stream", "--video", str(short)], "window of 32"),
        (["--stream", "--video", str(video), "--every", "0"], "--every"),
        (["--stream", "--video", str(video), "--queue", "0"], "--queue"),
        (["--stream", "--data", str(smoke["dataset"])], "--stream: reads --video or --camera"),
        (["--stream", "--video", str(video), "--fps", "10"], "--fps"),
        (["--stream", "--video", str(video), "--threads", "0"], "--threads"),
        (["--stream", "--video", str(video), "--engine", "onnxruntime"], "bench export"),
    ]
    for extra, named in cases:
        out = tmp_path / "s.csv"
        assert main(["predict", "--run", run, *extra, "--out", str(out)]) == 2, extra
        assert named in capsys.readouterr().err, extra
    # the short video: the CSV exists, complete (header only: no frame was emitted)
    main(["predict", "--stream", "--run", run, "--video", str(short), "--out", str(out)])
    assert out.read_text().strip() == "frame,capture_s,emit_s,latency_ms,force,status"
