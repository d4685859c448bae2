"""The faults tier, what a run reads: a corrupt frame cache, a dataset changed under its runs,
bad values and bad data on the command line, and hostile exports given to `bench runs import`.

Each fault runs real `bench` processes on a store of its own and is counted before and after
(tests/faultkit.py); `nox -s faults` runs them and writes results/reliability.md. The fast
test at the end checks the hostile imports' own helpers.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import faultkit  # tests/faultkit.py
import numpy as np
import pytest
from faultkit import BASELINE, SMOKE, Store, Trial


def fault_corrupt_cache(store: Store) -> Trial:
    (baseline,) = store.runs()
    (cache_file,) = (store.root / "cache" / "frames").glob("*_32px.u8")
    faultkit.overwrite(cache_file, 1000, 4096)
    forced = store.bench("run", *BASELINE, "--force")
    new = list(store.new_finished().values())
    same = len(new) == 1 and new[0] == baseline.data.metrics["test_r2"]
    detected = "corrupt" in forced.stderr + forced.stdout
    return Trial(
        "4096 bytes of the frame cache overwritten (size kept), then the baseline's "
        "`bench run --force`",
        "the corruption is reported, the cache rebuilt, and the forced run's test_r2 equals "
        "the baseline's",
        f"exit {forced.returncode}; corruption reported: {detected}; forced run test_r2 equals "
        f"the uncorrupted run's: {same}",
        forced.returncode == 0 and detected and same,
    )


def _same_size_pair(folder: Path) -> tuple[Path, Path] | None:
    sizes: dict[int, Path] = {}
    for frame in sorted(folder.glob("*.jpg"), key=lambda p: int(p.stem)):
        size = frame.stat().st_size
        if size in sizes and sizes[size].read_bytes() != frame.read_bytes():
            return sizes[size], frame
        sizes[size] = frame
    return None


def _synth(store: Store) -> Path:
    data = store.root / f"data-{time.time_ns()}"
    store.bench("data", "synth", "--out", str(data), "--profile", "smoke")
    return data


def fault_same_size_swap(store: Store) -> Trial:
    data = _synth(store)
    store.bench("run", *SMOKE, "--data", str(data))
    folder = sorted(p for p in data.iterdir() if p.is_dir())[0]
    pair = _same_size_pair(folder)
    if pair is None:
        return Trial("two same-size frames swapped", "", "no same-size pair found", False)
    a, b = pair
    store.fault_starts()
    stats = a.stat(), b.stat()
    content_a, content_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(content_b)
    b.write_bytes(content_a)
    os.utime(a, ns=(stats[0].st_atime_ns, stats[0].st_mtime_ns))
    os.utime(b, ns=(stats[1].st_atime_ns, stats[1].st_mtime_ns))
    again = store.bench("run", *SMOKE, "--data", str(data))
    reused = "(reused)" in again.stdout
    new = store.new_finished()
    return Trial(
        f"after a run on a dataset, the contents of two same-size frames ({a.name}, "
        f"{b.name}) swapped and their mtimes restored; the same command again",
        "the old run is not reused; a new run trains on the new content",
        f"exit {again.returncode}; old run reused: {reused}; new FINISHED runs: {len(new)}",
        again.returncode == 0 and not reused and len(new) == 1,
    )


def _edit_frame(frame: Path) -> None:
    """Paint a white square into a frame and save it again as a JPEG."""
    import cv2

    image = cv2.imread(str(frame))
    height, width = image.shape[:2]
    image[height // 4 : height // 2, width // 4 : width // 2] = 255
    cv2.imwrite(str(frame), image)


def _cache_rows(store: Store, data_hash: str) -> np.ndarray:
    path = store.root / "cache" / "frames" / f"{data_hash}_32px.u8"
    return np.fromfile(path, dtype=np.uint8).reshape(-1, 32, 32, 3)


def fault_dataset_edited(store: Store) -> Trial:
    from bench.data.cache import decode_frame

    data = _synth(store)
    store.bench("run", *SMOKE, "--data", str(data))
    (first,) = store.new_runs()
    frame = sorted(p for p in data.iterdir() if p.is_dir())[0] / "40.jpg"
    store.fault_starts()
    _edit_frame(frame)
    again = store.bench("run", *SMOKE, "--data", str(data))
    (second,) = store.new_runs()
    tags = [run.data.tags for run in (first, second)]
    old, new = (_cache_rows(store, t["bench.data_hash"]) for t in tags)
    changed = int((old != new).any(axis=(1, 2, 3)).sum()) if old.shape == new.shape else -1
    edited = decode_frame(str(frame), 32)
    served_new = bool((new == edited).all(axis=(1, 2, 3)).any())
    served_old = bool((old == edited).all(axis=(1, 2, 3)).any())
    hashes = all(tags[0][key] != tags[1][key] for key in ("bench.data_hash", "bench.config_hash"))
    return Trial(
        f"after a run on a dataset, {frame.parent.name}/{frame.name} edited (a white square "
        "painted in, saved again); the same command again",
        "a new content hash, so a new configuration hash and a new run (not reused); its "
        "frame cache holds the edited frame and differs from the old one in that frame only",
        f"exit {again.returncode}; reused: {'(reused)' in again.stdout}; data and config "
        f"hashes both new: {hashes}; second run {second.info.status}; cache rows that differ "
        f"from the first run's: {changed}; edited frame in the new cache: {served_new}, in "
        f"the old: {served_old}",
        again.returncode == 0 and "(reused)" not in again.stdout and hashes
        and second.info.status == "FINISHED" and changed == 1 and served_new
        and not served_old,
    )  # fmt: skip


#: Bad values of `bench run` and what its one-line error must say.
BAD_VALUES = (
    (["--set", "epochs=abc"], "epochs must be an integer"),
    (["--set", "lr=abc"], "lr must be a finite number"),
    (["--set", "epochs=1.5"], "epochs must be an integer"),
    (["--set", "lr=inf"], "lr must be a finite number"),
    (["--seed", "-1"], "seed must be an integer >= 0, got -1"),
    (["--window", "0"], "window must be an integer in [1, 32], got 0"),
    (["--set", "amp=fp8"], "amp must be one of off, bf16, fp16"),
    (["--set", "threads=0"], "threads must be an integer >= 1"),
    (["--set", "dropout=1"], "dropout must be a finite number in [0, 1)"),
    (["--set", "no_such_key=1"], "unknown --set key 'no_such_key'"),
    (["--set", "alpha=64"], "alpha = 64 > window = 32"),
    (["--split", "condition:object"], "split must be random, grouped or condition"),
)


def fault_bad_values(store: Store) -> Trial:
    codes, tracebacks, unnamed = [], 0, []
    for argv, named in BAD_VALUES:
        done = store.bench("run", *SMOKE, *argv)
        codes.append(done.returncode)
        tracebacks += "Traceback" in done.stderr
        if named not in done.stderr:
            unnamed.append(" ".join(argv))
    new = store.new_runs()
    return Trial(
        f"`bench run` with {len(BAD_VALUES)} bad values: "
        + ", ".join(" ".join(a) for a, _ in BAD_VALUES),
        "each exits 2 without a traceback, its error naming the value and what it must be, "
        "before any MLflow run is made",
        f"exit codes {sorted(set(codes))}, tracebacks {tracebacks}, errors that do not say "
        f"what was wrong: {unnamed or 'none'}, new MLflow runs {len(new)}",
        set(codes) == {2} and tracebacks == 0 and not unnamed and not new,
    )


def _truncate_frame(folder: Path) -> str:
    frame = folder / "5.jpg"
    frame.write_bytes(frame.read_bytes()[: frame.stat().st_size // 2])
    return "truncated JPEG"


def _garbage_frame(folder: Path) -> str:
    (folder / "6.jpg").write_bytes(b"\xff\xd8\xff" + os.urandom(3000))
    return "JPEG magic then garbage"


def _bad_label(folder: Path) -> str:
    lines = (folder / "test.txt").read_text().splitlines()
    lines[3] = "4,abc,0"
    (folder / "test.txt").write_text("\n".join(lines) + "\n")
    return "malformed label line"


def fault_bad_data(store: Store) -> Trial:
    notes, ok = [], True
    for damage in (_truncate_frame, _garbage_frame, _bad_label):
        data = _synth(store)
        what = damage(sorted(p for p in data.iterdir() if p.is_dir())[0])
        done = store.bench("run", *SMOKE, "--data", str(data))
        named = ".jpg" in done.stderr or "test.txt" in done.stderr
        ok &= done.returncode == 2 and named and "Traceback" not in done.stderr
        notes.append(f"{what}: exit {done.returncode}, file named {named}")
    new = store.new_runs()
    return Trial(
        "`bench run` on three damaged datasets: a truncated JPEG, a JPEG header followed by "
        "garbage, a malformed label line",
        "each exits 2 naming the file, without a traceback; no run is left behind",
        "; ".join(notes) + f"; new runs {len(new)}",
        ok and not new,
    )


# --------------------------------------------------------------------------- hostile imports

#: What a hostile export's linked file holds; found nowhere in the store afterwards.
SECRET = "visforce-secret-8f41c2: root:x:0:0:root:/root:/bin/bash"


def _baseline_export(store: Store, out: Path) -> Path:
    """`bench runs export` of the store's baseline run (named by a table CSV of its own, as a
    table would name it) into `out`, its run id then changed to a new one, so that the store
    would import it as a run it does not hold."""
    (baseline,) = [r for r in store.runs() if r.info.status == "FINISHED"]
    tables = store.root / "results" / "smoke"
    tables.mkdir(parents=True, exist_ok=True)
    (tables / "baseline.csv").write_text(f"row,run_ids\nbaseline,{baseline.info.run_id}\n")
    done = store.bench("runs", "export", "--profile", "smoke", "--results",
                       str(store.root / "results"), "--out", str(out))  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"bench runs export failed: {done.stderr[-2000:]}")
    return renamed(out, baseline.info.run_id, "f" * 32)


def renamed(export: Path, old: str, new: str) -> Path:
    """The export's run `old` made run `new` (its folder, run.json and index.csv)."""
    (export / old).rename(export / new)
    meta = json.loads((export / new / "run.json").read_text())
    meta["run_id"] = new
    (export / new / "run.json").write_text(json.dumps(meta, indent=1))
    index = export / "index.csv"
    index.write_text(index.read_text().replace(old, new))
    return export


def _imports(store: Store, export: Path, uri: str | None = None) -> subprocess.CompletedProcess:
    env = {**store.env, **({"MLFLOW_TRACKING_URI": uri} if uri else {})}
    return subprocess.run([sys.executable, "-m", "bench", "runs", "import", str(export)],
                          env=env, cwd=store.root, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


def _hostile_imports(store: Store, did: str, tamper: dict[str, Callable[[Path], str]]) -> Trial:
    """Each of `tamper` applied to a copy of the baseline's export, which is then imported.
    Handled when every import exits 2 with one line naming what it refused (what the tamper
    returns), no traceback and no run reaching the store, and the untampered export imports
    (into a scratch store, not the one counted)."""
    clean = _baseline_export(store, store.root / "exports" / "clean")
    store.fault_starts()
    cases = []
    for name, damage in tamper.items():
        export = store.root / "exports" / name
        shutil.copytree(clean, export, symlinks=True)
        named = damage(export)
        done = _imports(store, export)
        lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
        cases.append((name, done.returncode, len(lines) == 1, named in done.stderr,
                      "Traceback" in done.stderr))  # fmt: skip
    control = _imports(store, clean, f"sqlite:///{store.root / 'scratch.db'}").returncode == 0
    new = store.new_runs()
    observed = "; ".join(f"{name}: exit {code}, one line {one}, named {named}, traceback {tb}"
                         for name, code, one, named, tb in cases)  # fmt: skip
    ok = all(code == 2 and one and named and not tb for _, code, one, named, tb in cases)
    return Trial(
        did,
        "each import exits 2 with one line naming what it refused, no traceback, and no run "
        "of it reaches the store; the untampered export imports",
        f"{observed}; new runs in the store {len(new)}; the untampered export imports: {control}",
        ok and not new and control,
    )


def _secret_file(store: Store) -> Path:
    secret = store.root / "outside" / "passwd"
    secret.parent.mkdir(exist_ok=True)
    secret.write_text(SECRET + "\n")
    return secret


def stored_bytes_hold(root: Path, text: str) -> bool:
    """Whether any file of the store at `root` (its database, its artifacts) holds `text`."""
    needle = text.encode()
    places = [root / "mlflow.db", *(root / "mlruns").rglob("*")]
    return any(p.is_file() and not p.is_symlink() and needle in p.read_bytes() for p in places)


def fault_import_links(store: Store) -> Trial:
    secret = _secret_file(store)

    def file_link(export: Path) -> str:
        target = next(export.glob("*/artifacts/config.json"))
        target.unlink()
        target.symlink_to(secret)
        return str(target.relative_to(export))

    def folder_link(export: Path) -> str:
        artifacts = next(export.glob("*/artifacts"))
        shutil.rmtree(artifacts)
        artifacts.symlink_to(secret.parent, target_is_directory=True)
        return str(artifacts.relative_to(export))

    def metadata_link(export: Path) -> str:
        meta = next(export.glob("*/run.json"))
        copy = store.root / "outside" / "run.json"
        shutil.copy2(meta, copy)
        meta.unlink()
        meta.symlink_to(copy)
        return str(meta.relative_to(export))

    trial = _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run) "
                             "with a symbolic link out of it: an artifact, the artifacts "
                             "folder, run.json", {"an artifact linked out": file_link,
                                                  "the artifacts folder linked out": folder_link,
                                                  "run.json linked out": metadata_link})  # fmt: skip
    leaked = stored_bytes_hold(store.root, SECRET)
    trial.observed += f"; the linked file's text found in the store: {leaked}"
    trial.ok = trial.ok and not leaked
    return trial


def fault_import_out_of_limits(store: Store) -> Trial:
    def long_param(export: Path) -> str:
        meta_path = next(export.glob("*/run.json"))
        meta = json.loads(meta_path.read_text())
        meta["params"]["lr"] = "1" * 6001  # MLflow keeps 6000 characters of a param value
        meta_path.write_text(json.dumps(meta))
        return "param 'lr': a value of 6001 characters"

    def second_run_bad(export: Path) -> str:
        # Two runs, the first good: all or nothing, so neither may be written.
        first = next(p.name for p in export.iterdir() if (p / "run.json").is_file())
        shutil.copytree(export / first, export / ("e" * 32))
        second = export / ("e" * 32) / "run.json"
        meta = json.loads(second.read_text())
        meta["run_id"], meta["end_time"] = "e" * 32, meta["start_time"] - 1
        second.write_text(json.dumps(meta))
        index = (export / "index.csv").read_text().splitlines()
        index.append(index[1].replace(first, "e" * 32))
        (export / "index.csv").write_text("\n".join(index) + "\n")
        return "is before start_time"

    def future_metric(export: Path) -> str:
        metrics = next(export.glob("*/metrics.csv"))
        with metrics.open("a") as handle:
            handle.write(f"val_loss,0.1,99,{2**64}\n")
        return "outside 0.."

    return _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run) "
                            "holding what the store would refuse or cut: a 6001-character "
                            "param value; a second run ending before it starts; a metric "
                            "timestamp of 2**64", {"a param over MLflow's limit": long_param,
                                                   "a good run then a bad one": second_run_bad,
                                                   "a timestamp past 64 bits": future_metric})  # fmt: skip


def fault_import_malformed(store: Store) -> Trial:
    def truncated_meta(export: Path) -> str:
        meta = next(export.glob("*/run.json"))
        meta.write_bytes(meta.read_bytes()[: meta.stat().st_size // 2])
        return f"{meta.relative_to(export)}: cannot read it"

    def bad_metric_line(export: Path) -> str:
        metrics = next(export.glob("*/metrics.csv"))
        lines = metrics.read_text().splitlines()
        lines.insert(2, "val_loss,not-a-number,0,1")
        metrics.write_text("\n".join(lines) + "\n")
        return "line 3"

    def missing_artifact(export: Path) -> str:
        config = next(export.glob("*/artifacts/config.json"))
        config.unlink()
        return "listed in"

    return _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run), "
                            "malformed: run.json cut in half; metrics.csv with a value that is "
                            "no number; an artifact run.json lists, gone",
                            {"run.json cut in half": truncated_meta,
                             "a metric line that is no number": bad_metric_line,
                             "a listed artifact missing": missing_artifact})  # fmt: skip


FAULTS = [
    fault_corrupt_cache,
    fault_same_size_swap,
    fault_dataset_edited,
    fault_bad_values,
    fault_bad_data,
    fault_import_links,
    fault_import_out_of_limits,
    fault_import_malformed,
]


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("fault", FAULTS, ids=faultkit.fault_id)
def test_the_fault_is_handled_and_nothing_is_lost(fault, fault_baseline, fault_record, tmp_path):
    result = faultkit.run_fault(fault, fault_baseline, tmp_path / "store", fault_record)
    assert result.trial.ok, f"expected: {result.trial.expected}; observed: {result.trial.observed}"
    assert result.lost == []


def test_an_export_renamed_for_a_hostile_import_names_the_new_run_everywhere(tmp_path):
    old, new = "a" * 32, "f" * 32
    (tmp_path / old).mkdir()
    (tmp_path / old / "run.json").write_text(json.dumps({"run_id": old, "params": {}}))
    (tmp_path / "index.csv").write_text(f"run_id,experiment\n{old},visforce-smoke\n")
    renamed(tmp_path, old, new)
    assert [p.name for p in tmp_path.iterdir() if p.is_dir()] == [new]
    assert json.loads((tmp_path / new / "run.json").read_text())["run_id"] == new
    assert (tmp_path / "index.csv").read_text() == f"run_id,experiment\n{new},visforce-smoke\n"
    # A store that holds a file with the marker is found; one without it is not.
    root = tmp_path / "store"
    (root / "mlruns" / "1").mkdir(parents=True)
    (root / "mlflow.db").write_bytes(b"nothing here")
    assert not stored_bytes_hold(root, SECRET)
    (root / "mlruns" / "1" / "config.json").write_text(SECRET)
    assert stored_bytes_hold(root, SECRET)
