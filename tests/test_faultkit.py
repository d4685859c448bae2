"""The faults tier's machinery on a tiny store (tests/faultkit.py): a store is counted, two
counts are compared, a copied store counts as its template; and a tier's record renders as
its report (tests/faultreport.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import faultkit  # tests/faultkit.py
import faultreport  # tests/faultreport.py
import stores  # tests/stores.py
from faultkit import MODEL_ARTIFACTS, RUN_ARTIFACTS, Result, Snapshot, Trial
from mlflow.tracking import MlflowClient


def _files(folder: Path, names) -> Path:
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(f"{name}\n")
    return folder


def _finished_run(client, exp_id: str, tmp_path: Path) -> str:
    """A FINISHED run with everything a table needs: val_loss twice, test_r2 once, the six
    run artifacts, a split manifest and a READY force model with two files (9 artifacts)."""
    run_id = client.create_run(exp_id).info.run_id
    for step, value in enumerate((0.4, 0.3)):
        client.log_metric(run_id, "val_loss", value, step=step)
    client.log_metric(run_id, "test_r2", 0.5)
    files = _files(tmp_path / "run", [*RUN_ARTIFACTS, "split/manifest.csv"])
    for name in ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png"):
        client.log_artifact(run_id, str(files / name))
    client.log_artifact(run_id, str(files / "model" / "state_dict.pt"), "model")
    client.log_artifact(run_id, str(files / "split" / "manifest.csv"), "split")
    from mlflow.entities import LoggedModelOutput

    model = client.create_logged_model(exp_id, name="force_model", source_run_id=run_id)
    client.log_model_artifacts(model.model_id, str(_files(tmp_path / "m", MODEL_ARTIFACTS)))
    client.finalize_logged_model(model.model_id, "READY")
    client.log_outputs(run_id, [LoggedModelOutput(model.model_id, step=0)])
    client.set_terminated(run_id, "FINISHED")
    return run_id


def test_a_store_is_counted_and_two_counts_compared(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert faultkit.snapshot(uri) == Snapshot("absent", {})
    assert not (tmp_path / "mlflow.db").exists()  # counting creates no store
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("tiny", artifact_location=str(tmp_path / "artifacts"))
    done = _finished_run(client, exp_id, tmp_path)
    killed = client.create_run(exp_id).info.run_id
    client.log_metric(killed, "val_loss", 0.9, step=0)
    client.log_artifact(killed, str(_files(tmp_path / "k", ["partial.csv"]) / "partial.csv"))
    client.set_terminated(killed, "KILLED")

    before = faultkit.snapshot(uri)
    assert before.counts() == {"FINISHED": 1, "KILLED": 1, "metric values": 4, "artifacts": 10}
    assert before.describe() == "1 FINISHED, 1 KILLED; 4 metric values; 10 artifacts"
    assert faultkit.missing_artifacts(before.runs[done]) == []
    assert faultkit.losses(before, before) == []

    # A new FINISHED run without artifacts, a changed value, a deleted file, a state change.
    bare = client.create_run(exp_id).info.run_id
    client.set_terminated(bare, "FINISHED")
    client.log_metric(done, "test_r2", 0.25)
    (tmp_path / "artifacts" / done / "artifacts" / "trace.png").unlink()
    client.set_terminated(killed, "FAILED")
    after = faultkit.snapshot(uri)
    assert after.counts() == {"FINISHED": 2, "FAILED": 1, "metric values": 5, "artifacts": 9}
    assert sorted(faultkit.losses(before, after)) == sorted([
        f"run {done}: test_r2 changed from 0.5 to 0.25",
        f"run {done}: artifact trace.png is gone",
        f"run {killed} went from KILLED to FAILED",
        f"FINISHED run {done} lacks trace.png",
        f"FINISHED run {bare} lacks {', '.join(RUN_ARTIFACTS)}, split/, a READY force "
        f"model with {', '.join(MODEL_ARTIFACTS)}",
    ])  # fmt: skip
    # A run resumed to FINISHED loses nothing; a run gone is lost.
    client.set_terminated(killed, "FINISHED")
    resumed = faultkit.snapshot(uri)
    assert f"run {killed} went from FAILED to FINISHED" not in faultkit.losses(after, resumed)
    client.delete_run(bare)
    assert f"run {bare} (FINISHED) is gone" in faultkit.losses(after, faultkit.snapshot(uri))


def test_a_store_that_does_not_open_is_a_loss(tmp_path):
    (tmp_path / "mlflow.db").write_bytes(b"not a database" * 100)
    broken = faultkit.snapshot(f"sqlite:///{tmp_path}/mlflow.db")
    assert broken.store.startswith("does not open") and broken.runs == {}
    assert faultkit.losses(Snapshot("opens", {}), broken) == [f"the store {broken.store}"]


def test_a_copied_store_counts_as_its_template_from_its_own_files(tmp_path):
    """What the faults copy (tests/stores.py `clone_store`): a store whose artifacts are under
    its `mlruns/`; once the template is gone, the copy still counts the same, with nothing
    lost."""
    template = tmp_path / "template"
    template.mkdir()
    client = MlflowClient(tracking_uri=f"sqlite:///{template}/mlflow.db")
    exp_id = client.create_experiment("tiny", artifact_location=str(template / "mlruns" / "1"))
    _finished_run(client, exp_id, tmp_path)
    before = faultkit.snapshot(f"sqlite:///{template}/mlflow.db")
    store = faultkit.store_for(lambda store: None, template, tmp_path / "copy")
    shutil.rmtree(template)
    after = faultkit.snapshot(store.uri)
    assert after.describe() == "1 FINISHED; 3 metric values; 9 artifacts"
    assert faultkit.losses(before, after) == []
    # A fault on a new store gets the template's cache and no tracking store.
    (tmp_path / "t2" / "cache" / "frames").mkdir(parents=True)
    (tmp_path / "t2" / "mlflow.db").write_text("")
    new = faultkit.store_for(faultkit.on_a_new_store(lambda s: None), tmp_path / "t2",
                             tmp_path / "new")  # fmt: skip
    assert sorted(p.name for p in new.root.iterdir()) == ["cache"]
    assert faultkit.snapshot(new.uri) == Snapshot("absent", {})
    assert stores.COMPLETE not in {p.name for p in store.root.iterdir()}


def _result(name: str, ok: bool, lost: list[str]) -> Result:
    before = Snapshot("opens", {})
    trial = Trial(f"did {name}", f"expected {name}", f"observed {name} | piped", ok)
    return Result(name, trial, before, Snapshot("absent", {}), lost, 12.4)


def test_a_record_of_the_tier_renders_as_its_report(tmp_path, monkeypatch):
    monkeypatch.setattr(faultreport, "code_state", lambda: ("c0ffee", []))
    record = tmp_path / "record.jsonl"
    recorder = faultreport.Recorder(str(record))
    recorder.add(_result("sigterm", True, []))
    recorder.add(_result("sigkill", True, ["run r is gone", "the store broke"]))
    recorder.close()
    stamp, faults, end = faultreport.read_record(record)
    assert stamp["commit"] == "c0ffee" and [f["fault"] for f in faults] == ["sigterm", "sigkill"]
    text = faultreport.render(stamp, faults, end)
    assert "`nox -s faults` (tests/test_faults_*.py) on code commit `c0ffee`, stamped" in text
    assert "the tree changed while it ran" not in text
    assert "**1 of 2 faults handled.**" in text
    assert ("| 1 | `sigterm` | handled | no runs; 0 metric values; 0 artifacts | store absent "
            "| nothing |") in text  # fmt: skip
    assert "| 2 | `sigkill` | **NOT handled** |" in text and "| 2 item(s) |" in text
    assert "- Observed: observed sigterm | piped (expected outcome observed: yes)" in text
    assert "### 2. `sigkill`: NOT handled" in text
    assert "- Lost (the comparison): run r is gone; the store broke" in text
    assert "- Time: 12 s" in text
    # The report is written, and the exit says whether every fault was handled.
    assert faultreport.main([str(record), str(tmp_path / "out" / "r.md")]) == 1
    assert (tmp_path / "out" / "r.md").read_text() == text
    # A tree that changed while the tier ran is said so; uncommitted files are named.
    ended = {"wall": 90.0, "ended": {"commit": "c0ffee", "dirty": ["bench/cli.py"]}}
    changed = faultreport.render(stamp, faults[:1], ended)
    assert "; the tree changed while it ran" in changed and "**1 of 1 faults handled.**" in changed
    assert "1.5 min (90 s, the baseline run included)" in changed
    dirty = faultreport.render({**stamp, "dirty": ["bench/cli.py"]}, faults[:1], ended)
    assert "`c0ffee` **with uncommitted changes** (bench/cli.py), stamped" in dirty
    assert "the tree changed while it ran" not in dirty


def test_a_record_that_is_not_one_is_refused_naming_its_line(tmp_path, capsys):
    record = tmp_path / "record.jsonl"
    record.write_text(json.dumps({"commit": "c0ffee", "dirty": []}) + "\n{not json\n")
    assert faultreport.main([str(record), str(tmp_path / "r.md")]) == 2
    assert f"error: {record}: line 2 is not JSON" in capsys.readouterr().err
    record.write_text(json.dumps({"fault": "sigterm"}) + "\n")
    assert faultreport.main([str(record), str(tmp_path / "r.md")]) == 2
    assert "line 1 is not the stamp" in capsys.readouterr().err
    assert faultreport.main([str(tmp_path / "none.jsonl"), str(tmp_path / "r.md")]) == 2
    assert "no such record" in capsys.readouterr().err
    assert not (tmp_path / "r.md").exists()
