"""Bad inputs to `bench server`, `bench data import`, `bench predict`, `bench register` and
`bench runs` are refused in one line naming the argument, exit status 2, nothing left
behind."""

from __future__ import annotations

import re
import socket
import time

import cv2
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.commands import server as server_command_line
from bench.store import server

_LOGS = re.compile(r"^\d{4}/\d\d/\d\d [\d:]+ INFO mlflow")  # MLflow making a new store


@pytest.fixture
def bad_store(tmp_path, monkeypatch):
    """A tracking store of its own, the working directory in tmp."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/bad.db")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _one_line(text: str) -> str:
    assert "Traceback" not in text
    lines = [line for line in text.strip().splitlines() if not _LOGS.match(line)]
    assert len(lines) == 1, text
    return lines[0]


# --------------------------------------------------------------------------- bench server


def _closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound once, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def no_server(monkeypatch):
    """Fail the test if `bench server` gets as far as starting MLflow."""

    def refuse(command, env=None):
        raise AssertionError(f"the server was started: {command}")

    monkeypatch.setattr(server_command_line, "server_process_group", refuse)


def test_server_with_an_unreachable_database_says_so_at_once(no_server, tmp_path, capsys):
    port = _closed_port()
    uri = f"postgresql://bench@127.0.0.1:{port}/visforce"
    start = time.perf_counter()
    code = main(["server", "--backend-store-uri", uri, "--port", str(_closed_port()),
                 "--artifacts-destination", str(tmp_path / "artifacts")])  # fmt: skip
    seconds = time.perf_counter() - start
    assert code == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(
        f"error: --backend-store-uri: cannot connect to 'postgresql+psycopg2://bench@127.0.0.1:"
        f"{port}/visforce': "
    )
    assert "Connection refused" in line
    assert seconds < 20  # MLflow alone retries for about 100 s
    assert not (tmp_path / "artifacts").exists()


def test_a_postgresql_connection_gets_a_timeout(monkeypatch):
    """The connect timeout reaches the driver, so a database that never answers (a host
    dropping packets) is given up after 5 s, not the driver's default of forever."""
    import sqlalchemy

    seen = {}

    class Engine:  # what the driver does after 5 s without an answer
        def connect(self):
            raise sqlalchemy.exc.OperationalError("connect", {}, OSError("timeout expired"))

        def dispose(self):
            seen["disposed"] = True

    def engine(uri, **kwargs):
        seen.update(uri=uri, **kwargs)
        return Engine()

    monkeypatch.setattr(sqlalchemy, "create_engine", engine)
    with pytest.raises(ValueError, match="cannot connect to .*: timeout expired$"):
        server.check_connects("postgresql+psycopg2://bench@10.0.0.1:5432/visforce")
    assert seen["connect_args"] == {"connect_timeout": 5} and seen["disposed"]


def test_server_refuses_a_sqlite_file_in_a_missing_folder_and_creates_no_new_one(
    no_server, tmp_path, capsys
):
    missing = tmp_path / "nowhere" / "mlflow.db"
    code = main(["server", "--backend-store-uri", f"sqlite:///{missing}",
                 "--port", str(_closed_port())])  # fmt: skip
    assert code == 2
    assert _one_line(capsys.readouterr().err) == (
        f"error: --backend-store-uri: 'sqlite:///{missing}': the folder {missing.parent} "
        "does not exist"
    )
    new = tmp_path / "new.db"
    server.check_connects(f"sqlite:///{new}")  # MLflow creates it on its first start
    assert not new.exists()


# --------------------------------------------------------------------------- bench data import

FPS, SIZE, N_FRAMES = 30.0, 32, 200


def _recording(folder) -> tuple:
    """A 200-frame MJPG AVI (random frames), its first half of bytes, and a force log
    covering video time -1..8 s (the video lasts 200 / 30 = 6.67 s)."""
    video = folder / "video.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (SIZE, SIZE))
    assert writer.isOpened()
    rng = np.random.default_rng(0)
    for _ in range(N_FRAMES):
        writer.write(rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8))
    writer.release()
    cut = folder / "cut.avi"
    data = video.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # the header (200 frames) survives, the rest not
    forces = folder / "forces.csv"
    times = np.arange(-1.0, 8.0, 0.001)
    forces.write_text("t,fz\n" + "".join(f"{t:.3f},{1 + t:.4f}\n" for t in times))
    return video, cut, forces


def _decoded(video) -> int:
    capture = cv2.VideoCapture(str(video))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


def _import(video, forces, out, *extra) -> int:
    return main(["data", "import", "--video", str(video), "--forces", str(forces),
                 "--object", "sponge", "--angle", "10", "--lux", "550", "--out", str(out),
                 *extra])  # fmt: skip


def test_a_truncated_video_is_refused_unless_allowed_short(tmp_path, capsys):
    video, cut, forces = _recording(tmp_path)
    decoded = _decoded(cut)
    assert 0 < decoded < N_FRAMES and _decoded(video) == N_FRAMES
    out = tmp_path / "dataset"

    assert _import(video, forces, out) == 0  # the whole file: no complaint
    assert len(list((out / "sponge_10_75").glob("*.jpg"))) == N_FRAMES
    capsys.readouterr()

    out = tmp_path / "cut-dataset"
    assert _import(cut, forces, out) == 2
    err = capsys.readouterr().err
    refusal = [line for line in err.splitlines() if line.startswith("bench data import")]
    assert refusal == [
        f"bench data import: refused: --video {cut}: the container declares {N_FRAMES} frames "
        f"but {decoded} decode (a truncated or damaged file); pass --allow-short to import "
        f"the {decoded} that do"
    ]
    assert "Traceback" not in err and not out.exists()

    assert _import(cut, forces, out, "--allow-short") == 0
    err = capsys.readouterr().err
    assert (f"warning: --video {cut}: the container declares {N_FRAMES} frames but {decoded} "
            f"decode; importing those {decoded} (--allow-short)") in err  # fmt: skip
    assert len(list((out / "sponge_10_75").glob("*.jpg"))) == decoded


# --------------------------------------------------------------------------- runs by name


@pytest.fixture
def failed_run(bad_store):
    client = MlflowClient()
    exp_id = client.create_experiment("visforce-smoke")
    run = client.create_run(exp_id, tags={"bench.error": "RuntimeError: shape mismatch\nmore"})
    client.set_terminated(run.info.run_id, "FAILED")
    return run.info.run_id


def test_predict_and_register_name_the_state_of_a_failed_run(failed_run, bad_store, capsys):
    why = f"run {failed_run} is FAILED (bench.error: RuntimeError: shape mismatch)"
    video = bad_store / "clip.mp4"  # never opened: the run is refused first
    assert main(["predict", "--run", failed_run, "--video", str(video)]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"error: --run: {why}: only a FINISHED run has a model to predict with"
    )
    assert main(["register", failed_run, "--name", "forces"]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"error: RUN_ID: {why}: only a FINISHED run has a model to register"
    )
    assert MlflowClient().search_registered_models() == []
    assert not (bad_store / "trace.csv").exists()


def test_runs_of_an_unknown_experiment_name_the_known_ones(failed_run, bad_store, capsys):
    assert main(["runs", "--experiment", "visforce-smok"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert _one_line(err) == (
        f"error: --experiment: no experiment named 'visforce-smok' in sqlite:///{bad_store}/"
        "bad.db; known: Default, visforce-smoke"
    )
    assert main(["runs", "--experiment", "visforce-smoke"]) == 0
    assert capsys.readouterr().out == "no RUNNING runs\n"


# --------------------------------------------------------------------------- streams, costs, exports


RUN_ID = "0" * 32


def test_a_negative_camera_index_is_refused_before_opencv_sees_it(bad_store, capsys):
    code = main(["predict", "--stream", "--run", RUN_ID, "--camera", "-1"])
    assert code == 2  # OpenCV given -1 ends the process in SIGSEGV here
    assert "argument --camera: expected an integer >= 0, got '-1'" in capsys.readouterr().err


@pytest.mark.parametrize("fps", ["0", "-5", "nan", "inf", "1e308"])
def test_a_frame_rate_outside_its_range_is_named(bad_store, capsys, fps):
    code = main(["predict", "--stream", "--realtime", "--run", RUN_ID, "--video", "v.mp4",
                 "--fps", fps])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert f"argument --fps: expected frames per second in (0, 10000], got '{fps}'" in err


def test_a_short_video_is_named_against_the_count_its_container_declares(tmp_path):
    from bench.serving.models import UsageError
    from bench.serving.video import declared_frames, short_video

    video, cut, _ = _recording(tmp_path)
    decoded = _decoded(cut)
    assert declared_frames(cut) == declared_frames(video) == N_FRAMES
    assert short_video(video, N_FRAMES, allow_short=False) is None
    with pytest.raises(UsageError) as refused:
        short_video(cut, decoded, allow_short=False)
    assert str(refused.value) == (
        f"--video {cut}: {decoded} of the {N_FRAMES} frames its container declares could be "
        f"read (a truncated or damaged file); pass --allow-short to use the {decoded} frames"
    )
    assert short_video(cut, decoded, allow_short=True) == (
        f"warning: --video {cut}: {decoded} of the {N_FRAMES} frames its container declares "
        f"could be read (a truncated or damaged file); the trace ends at frame {decoded - 1}"
    )


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--profile", "nosuch"], "argument --profile: invalid choice: 'nosuch'"),
        (["--expected-epochs", "-3"], "argument --expected-epochs: expected an integer >= 1"),
        (["--jobs", "0"], "argument --jobs: expected an integer >= 1"),
        (["--seeds", "0"], "argument --seeds: expected an integer >= 1"),
        (["--repeats", "0"], "argument --repeats: expected an integer >= 1"),
        (["--models", "nosuch"], "--models: no such model nosuch; see `bench list`"),
        (["--data", "missing-folder"], "--data missing-folder: no such dataset folder"),
        (["--write", "--write-name", "../../x.md"], "--write-name '../../x.md': expected a file"),
        (["--write", "--out", "a-file/sub"], "--out a-file/sub: cannot be written"),
    ],
)  # fmt: skip
def test_bench_perf_train_refuses_what_it_cannot_honour_before_measuring(
    bad_store, capsys, extra, named
):
    (bad_store / "a-file").write_text("not a folder\n")
    before = sorted(p.name for p in bad_store.iterdir())
    code = main(["perf", "train", "--profile", "smoke", "--tables", "2", *extra])
    assert code == 2
    assert named in capsys.readouterr().err
    assert sorted(p.name for p in bad_store.iterdir()) == before  # nothing written
    assert not (bad_store.parent / "x.md").exists()


def test_a_table_check_of_a_negative_seed_count_names_the_argument(bad_store, capsys):
    assert main(["table", "1", "--check", "--seeds", "-2"]) == 2
    assert "argument --seeds: expected an integer >= 1, got '-2'" in capsys.readouterr().err


def test_an_export_destination_is_checked_before_any_work(bad_store, capsys):
    taken = bad_store / "taken.onnx"
    taken.write_bytes(b"someone's file")
    (bad_store / "a-file").write_text("")
    cases = [
        (taken, f"--out {taken}: exists; pass --force to replace it"),
        (bad_store, f"--out {bad_store}: is a folder; name the file to write"),
        (bad_store / "a-file" / "x.onnx", f"--out {bad_store / 'a-file' / 'x.onnx'}: cannot be "
         "written"),
    ]  # fmt: skip
    for out, message in cases:
        assert main(["export", RUN_ID, "--format", "onnx", "--out", str(out)]) == 2
        assert _one_line(capsys.readouterr().err).startswith(f"error: {message}")
    assert taken.read_bytes() == b"someone's file"
    # With --force the destination passes, and the unknown run is what is named next.
    assert main(["export", RUN_ID, "--format", "onnx", "--out", str(taken), "--force"]) == 2
    assert f"RUN_ID '{RUN_ID}': no such MLflow run" in capsys.readouterr().err
    assert taken.read_bytes() == b"someone's file"
