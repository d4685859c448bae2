"""`bench export` on a smoke run: the ONNX and torch.export files predict the forces of the
run's pyfunc model on its real test clips, are logged to the run with the checked
difference, and the mistakes exit 2 naming the argument."""

from __future__ import annotations

import contextlib
import io
import re

import mlflow
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness
from bench.recipe.prepare import decode_frames, prepare_data
from bench.serving.engines import ExportedProgramModel, OnnxForceModel, load_exported, onnx_for_run
from bench.serving.export import export_run
from bench.serving.models import UsageError, logged_model_uri

pytestmark = pytest.mark.slow

#: A shorter window than the profile's 32: the exporters unroll the LSTM over the window,
#: so this keeps the module's exports at a few seconds each.
WINDOW = 8
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def smoke(module_store):
    """One smoke run of resnet50_lstm, exported once as ONNX by the command."""
    config = harness.resolve_config("resnet50_lstm", profile="smoke", window=WINDOW)
    outcome = harness.run(config, progress=False)
    assert outcome.status == "FINISHED"
    client = MlflowClient()
    before = client.get_run(outcome.run_id).data
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["export", outcome.run_id, "--format", "onnx"])
    data = prepare_data(config, progress=False)
    cache = decode_frames(config, data, progress=False)
    targets = np.asarray(data.split.test[:3], dtype=np.int64)
    clips = np.stack([cache[t - WINDOW + 1 : t + 1].transpose(3, 0, 1, 2) for t in targets])
    pyfunc = mlflow.pyfunc.load_model(logged_model_uri(outcome.run_id),
                                      model_config={"device": "cpu"})  # fmt: skip
    return {
        "config": config,
        "run_id": outcome.run_id,
        "before": before,
        "export": (code, out.getvalue(), err.getvalue()),
        "n_test": len(data.split.test),
        "clips": np.ascontiguousarray(clips),
        "expected": np.asarray(pyfunc.predict(np.ascontiguousarray(clips)), dtype=np.float64),
    }


def _assert_matches_the_run(engine, smoke) -> None:
    """`engine` gives the pyfunc model's forces on the same clips, one at a time and as a
    batch of three."""
    clips, expected = smoke["clips"], smoke["expected"]
    assert clips.shape == (3, 3, WINDOW, 32, 32) and np.isfinite(expected).all()
    assert (engine.window, engine.image_size) == (WINDOW, 32)
    one_by_one = np.concatenate([engine.predict(clips[i : i + 1]) for i in range(3)])
    batched = engine.predict(clips)
    assert batched.dtype == np.float64 and batched.shape == (3,)
    np.testing.assert_allclose(one_by_one, expected, rtol=0, atol=TOLERANCE)
    np.testing.assert_allclose(batched, expected, rtol=0, atol=TOLERANCE)
    with pytest.raises(ValueError, match="expected uint8"):
        engine.predict(clips.astype(np.float32))


def test_export_onnx_logs_the_file_the_difference_and_what_it_was_checked_on(smoke):
    code, printed, errors = smoke["export"]
    assert code == 0, errors
    run_id, n_clips = smoke["run_id"], min(64, smoke["n_test"])
    assert n_clips >= 10
    client = MlflowClient()
    artifacts = [a.path for a in client.list_artifacts(run_id, "export")]
    assert "export/force_model.onnx" in artifacts
    data = client.get_run(run_id).data
    diff = data.metrics["export_onnx_max_abs_diff_n"]
    assert 0 <= diff <= TOLERANCE
    assert data.tags["bench.export.onnx"] == "export/force_model.onnx"
    assert data.tags["bench.export.onnx.checked_on"] == f"{n_clips} test clips"
    assert f"runs:/{run_id}/export/force_model.onnx" in printed
    assert f"on {n_clips} test clips" in printed and f"{diff:.3g} N" in printed
    # Nothing the run had before changed: its params, and its tags apart from the new ones.
    before = smoke["before"]
    assert data.params == before.params
    assert before.tags.items() <= data.tags.items()
    assert {k for k in data.tags if k not in before.tags} == {
        "bench.export.onnx",
        "bench.export.onnx.checked_on",
        "bench.export.onnx.model",
    }


def test_the_onnx_export_is_a_logged_model_of_its_own_that_predicts_the_runs_forces(smoke):
    import mlflow

    uri = MlflowClient().get_run(smoke["run_id"]).data.tags["bench.export.onnx.model"]
    info = mlflow.models.get_model_info(uri)
    assert "onnx" in info.flavors and info.run_id == smoke["run_id"]
    (clips,) = info.signature.inputs.inputs
    assert clips.type == np.dtype(np.uint8) and clips.shape == (-1, 3, WINDOW, 32, 32)
    (force,) = info.signature.outputs.inputs
    assert force.type == np.dtype(np.float32)
    logged = MlflowClient().get_logged_model(uri.removeprefix("models:/"))
    assert logged.experiment_id == MlflowClient().get_run(smoke["run_id"]).info.experiment_id
    out = mlflow.pyfunc.load_model(uri).predict(smoke["clips"])
    forces = np.asarray(out["force"] if isinstance(out, dict) else out, dtype=np.float64)
    np.testing.assert_allclose(forces.reshape(-1), smoke["expected"], rtol=0, atol=TOLERANCE)


def test_onnx_of_the_run_predicts_the_runs_forces(smoke):
    engine = onnx_for_run(smoke["run_id"], threads=1)
    assert isinstance(engine, OnnxForceModel)
    assert engine.uri == f"runs:/{smoke['run_id']}/export/force_model.onnx"
    _assert_matches_the_run(engine, smoke)


def _write_video(path, n_frames: int, size: int = 48) -> None:
    import cv2

    rng = np.random.default_rng(3)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (size, size))
    assert writer.isOpened()
    for _ in range(n_frames):
        writer.write(rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    writer.release()


def test_predict_on_onnxruntime_gives_the_eager_forces_of_the_same_frames(smoke, tmp_path, capsys):
    import pandas as pd

    video = tmp_path / "clip.mp4"
    _write_video(video, 20)
    run = smoke["run_id"]
    traces = {}
    for engine in ("torch", "onnxruntime"):
        for stream in (False, True):
            out = tmp_path / f"{engine}-{stream}.csv"
            argv = ["predict", "--run", run, "--video", str(video), "--engine", engine,
                    "--out", str(out), *(["--stream", "--full-window"] if stream else [])]  # fmt: skip
            assert main(argv) == 0, capsys.readouterr().err
            traces[engine, stream] = pd.read_csv(out)
    printed = capsys.readouterr().out
    assert "(onnxruntime, full window" in printed
    eager = traces["torch", False]
    assert eager["frame"].tolist() == list(range(WINDOW - 1, 20))
    for key, trace in traces.items():
        assert trace["frame"].tolist() == eager["frame"].tolist(), key
        np.testing.assert_allclose(trace["force"], eager["force"], rtol=0, atol=TOLERANCE)
    # the incremental path of this CNN + LSTM, through the same command, gives them too
    out = tmp_path / "incremental.csv"
    assert (
        main(["predict", "--run", run, "--video", str(video), "--stream", "--out", str(out)]) == 0
    )
    assert "incremental (CNNLSTMRegressor)" in capsys.readouterr().out
    np.testing.assert_allclose(pd.read_csv(out)["force"], eager["force"], rtol=0, atol=1e-5)


def test_export_pt2_writes_a_copy_that_predicts_the_runs_forces(smoke, tmp_path, capsys):
    out = tmp_path / "copies" / "model.pt2"
    code = main(["export", smoke["run_id"], "--format", "pt2", "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert f"wrote {out}" in printed.out
    engine = load_exported(out)
    assert isinstance(engine, ExportedProgramModel)
    _assert_matches_the_run(engine, smoke)
    client = MlflowClient()
    assert "export/force_model.pt2" in [
        a.path for a in client.list_artifacts(smoke["run_id"], "export")
    ]
    data = client.get_run(smoke["run_id"]).data
    assert 0 <= data.metrics["export_pt2_max_abs_diff_n"] <= TOLERANCE
    assert data.tags["bench.export.pt2"] == "export/force_model.pt2"


def test_a_difference_beyond_the_tolerance_logs_nothing(smoke, monkeypatch):
    import bench.serving.export

    run_id = smoke["run_id"]
    client = MlflowClient()
    history = len(client.get_metric_history(run_id, "export_pt2_max_abs_diff_n"))
    listed = [a.path for a in client.list_artifacts(run_id, "export")]
    monkeypatch.setattr(bench.serving.export, "_max_abs_diff", lambda *args: 0.25)
    with pytest.raises(UsageError, match=r"--format pt2: .* up to 0\.25 N on 2 test clips"):
        export_run(run_id, "pt2", max_clips=2)
    assert len(client.get_metric_history(run_id, "export_pt2_max_abs_diff_n")) == history
    assert [a.path for a in client.list_artifacts(run_id, "export")] == listed


def test_a_network_the_exporter_cannot_trace_names_the_format(smoke, monkeypatch, capsys):
    import bench.serving.export

    def refuse(*args):
        raise RuntimeError("data-dependent control flow\n(pages of the tracer's own text)")

    monkeypatch.setattr(bench.serving.export, "_export", refuse)
    listed = [a.path for a in MlflowClient().list_artifacts(smoke["run_id"], "export")]
    assert main(["export", smoke["run_id"], "--format", "onnx", "--max-clips", "1"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --format onnx: the network of model resnet50_lstm cannot be exported: "
        "RuntimeError: data-dependent control flow"
    )
    assert [a.path for a in MlflowClient().list_artifacts(smoke["run_id"], "export")] == listed


def test_mistakes_exit_2_naming_the_argument(smoke, tmp_path, capsys):
    assert main(["export", "0" * 32, "--format", "onnx"]) == 2
    assert "RUN_ID" in capsys.readouterr().err
    assert main(["export", smoke["run_id"], "--format", "onnx", "--max-clips", "0"]) == 2
    assert "--max-clips" in capsys.readouterr().err
    assert main(["export", smoke["run_id"], "--format", "tflite"]) == 2
    assert "--format" in capsys.readouterr().err
    experiment = MlflowClient().get_run(smoke["run_id"]).info.experiment_id
    with mlflow.start_run(experiment_id=experiment):
        bare = mlflow.active_run().info.run_id  # a run with neither a model nor an export
    with pytest.raises(UsageError, match=f"--run {bare}: the run has no exported ONNX") as err:
        onnx_for_run(bare)
    assert f"`bench export {bare} --format onnx`" in str(err.value)
    assert main(["export", bare, "--format", "onnx"]) == 2
    assert "no logged 'force_model'" in capsys.readouterr().err
    for name in ("model.txt", "model.onnx"):
        (tmp_path / name).write_text("not a model")
    for name, named in (("model.txt", "expected an exported force model"),
                        ("none.onnx", "no such file"),
                        ("model.onnx", "not an ONNX model")):  # fmt: skip
        path = tmp_path / name
        with pytest.raises(UsageError, match=re.escape(f"--model-file {path}: {named}")):
            load_exported(path)
