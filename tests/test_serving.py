"""A logged force model serves from its own files: in a fresh virtualenv that holds only the
model's requirements.txt (no `bench`, no project on the path), `mlflow models serve
--env-manager local` answers `/invocations` with the forces the project's own
`pyfunc.load_model(...).predict` gives (slow: the virtualenv installs torch)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from postgres import free_port  # tests/postgres.py

from bench.force_model import MODEL_NAME, example_clip, pip_requirements
from bench.lifecycle import harness
from bench.recipe.prepare import prepare_data

pytestmark = [pytest.mark.slow, pytest.mark.venv, pytest.mark.server]

SERVE_WAIT = 240  # seconds for the server to answer /ping


def _post(url: str, payload: dict) -> dict:
    request = urllib.request.Request(url, data=json.dumps(payload).encode(),
                                     headers={"Content-Type": "application/json"})  # fmt: skip
    with urllib.request.urlopen(request, timeout=120) as response:
        return json.loads(response.read())


def test_a_logged_model_serves_in_an_environment_of_its_own_requirements(request, tmp_path):
    # A virtualenv of the requirements a logged force model declares, outside the project.
    # Made first: installing them (torch among them) takes minutes and needs no run; the
    # model's own file is compared below.
    outside = tmp_path / "outside"
    outside.mkdir()
    declared = outside / "requirements.txt"
    # What `log_force_model` declares, and MLflow's own pin, which `log_model` adds to it.
    declared.write_text("\n".join([f"mlflow=={mlflow.__version__}", *pip_requirements()]) + "\n")
    env_dir = outside / "env"
    # About 4.4 GB (torch and its CUDA libraries): removed after the test, since pytest keeps
    # the temporary folders of the last three test runs.
    request.addfinalizer(lambda: shutil.rmtree(env_dir, ignore_errors=True))
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True)
    python, mlflow_cli = env_dir / "bin" / "python", env_dir / "bin" / "mlflow"
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    clean["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"  # activated
    # One thread in the server and here: a parallel reduction on another thread count gives
    # other last digits (1e-8), whichever thread count this process was left with.
    clean["OMP_NUM_THREADS"] = "1"
    # --no-compile: the interpreter compiles what the server imports; the rest of torch's
    # thousands of modules need no bytecode written ahead.
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-compile", "-r",
                    str(declared)], check=True, cwd=outside, env=clean)  # fmt: skip
    probe = subprocess.run([str(python), "-c", "import bench"], cwd=outside, env=clean,
                           capture_output=True, text=True)  # fmt: skip
    assert probe.returncode != 0 and "No module named 'bench'" in probe.stderr

    # One smoke run, trained here in a store of this test's own (the data store's copy): the
    # test needs one logged model, not the tables' trained store, and waits for no other.
    request.getfixturevalue("store")
    config = harness.resolve_config("tdl_simplified", profile="smoke")
    outcome = harness.run(config, progress=False)
    assert outcome.status == "FINISHED"
    run = MlflowClient().get_run(outcome.run_id)
    (output,) = run.outputs.model_outputs
    model_id = MlflowClient().get_logged_model(output.model_id).model_id
    assert MlflowClient().get_logged_model(model_id).name == MODEL_NAME
    local = Path(mlflow.artifacts.download_artifacts(f"models:/{model_id}",
                                                     dst_path=str(tmp_path / "model")))  # fmt: skip
    # A real clip and two random ones, and the forces the project's own loader gives them.
    data = prepare_data(config, progress=False)
    first = example_clip(data, config.window, config.image_size)
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (2, *first.shape[1:]), dtype=np.uint8)
    clips = np.concatenate([first, noise])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        expected = mlflow.pyfunc.load_model(str(local)).predict(clips)
    finally:
        torch.set_num_threads(threads)

    # The environment holds exactly what the model declares: its requirements.txt is the one
    # installed above, and pip finds nothing of it missing or conflicting there.
    def pins(path: Path) -> set[str]:
        lines = (line.strip() for line in path.read_text().splitlines())
        return {line for line in lines if line and not line.startswith("#")}

    assert pins(local / "requirements.txt") == pins(declared)
    checked = subprocess.run([str(python), "-m", "pip", "install", "--dry-run", "-q", "-r",
                              str(local / "requirements.txt")], cwd=outside, env=clean,
                             capture_output=True, text=True)  # fmt: skip
    assert checked.returncode == 0 and "Would install" not in checked.stdout, checked.stdout

    port = free_port()
    log = (outside / "serve.log").open("w")
    server = subprocess.Popen(
        [str(mlflow_cli), "models", "serve", "-m", str(local), "--env-manager", "local",
         "--host", "127.0.0.1", "-p", str(port)],
        cwd=outside, env=clean, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + SERVE_WAIT
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=5):
                    break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                if server.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(
                        f"the server did not answer:\n{(outside / 'serve.log').read_text()}"
                    )
                time.sleep(1.0)
        answer = _post(f"http://127.0.0.1:{port}/invocations", {"inputs": clips.tolist()})
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)
        log.close()
    served = np.asarray(answer["predictions"], dtype=np.float64).reshape(-1)
    assert served.shape == (3,)
    np.testing.assert_allclose(served, expected, rtol=0, atol=1e-9)
    assert len(set(np.round(expected, 6))) >= 2  # not one constant force
