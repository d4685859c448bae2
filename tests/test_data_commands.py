"""`bench data check|index|synth`: output shapes, exit codes, refusals."""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.commands import data as commands


def run(argv: list[str]) -> int:
    """Parse and run `bench <argv>` with only the data commands registered."""
    parser = argparse.ArgumentParser(prog="bench")
    commands.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def write_condition(root: Path, name: str, forces: dict[int, float], images=None) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    ok, jpeg = cv2.imencode(".jpg", np.full((8, 8, 3), (30, 90, 200), np.uint8))  # not gray
    for frame in forces if images is None else images:
        (folder / f"{frame}.jpg").write_bytes(jpeg.tobytes())
    (folder / "test.txt").write_text("".join(f"{n},{f},0\n" for n, f in forces.items()))
    return folder


# Every test in its own folder, with its own cache (and store).
pytestmark = pytest.mark.usefixtures("new_store")


@pytest.fixture
def dataset(tmp_path) -> Path:
    root = tmp_path / "data"
    write_condition(root, "paper cup_10_75", {2: 0.5, 10: 1.5, 1: -0.01})
    write_condition(root, "sponge_0_50", {1: 0.25})
    return root


def test_check_json_shape_and_exit_0(dataset, capsys):
    assert run(["data", "check", str(dataset), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {
        "root": str(dataset),
        "n_conditions": 2,
        "n_frames": 4,
        "conditions": [
            {
                "name": "paper cup_10_75",
                "object": "papercup",
                "angle": 10,
                "lux": 550,
                "n_frames": 3,
                "force_min": -0.01,
                "force_max": 1.5,
            },
            {
                "name": "sponge_0_50",
                "object": "sponge",
                "angle": 0,
                "lux": 350,
                "n_frames": 1,
                "force_min": 0.25,
                "force_max": 0.25,
            },
        ],
        "problems": [],
        "warnings": [],
    }


def test_check_finds_a_corrupt_image_and_exits_1(dataset, capsys):
    broken = dataset / "sponge_0_50" / "1.jpg"
    broken.write_bytes(b"\xff\xd8\xff\xe0" + b"\x00" * 40)  # JPEG magic, no JPEG
    assert run(["data", "check", str(dataset), "--json"]) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_frames"] == 3
    assert summary["problems"] == [
        {"path": str(broken), "line": None, "message": "image does not decode as a JPEG (44 bytes)"}
    ]


def test_check_human_summary(dataset, capsys):
    (dataset / "sponge_0_50" / "test.txt").write_text("1,0.25,0\n2,oops,0\n")
    assert run(["data", "check", str(dataset)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{dataset}: 2 conditions, 4 frames"
    assert "paper cup_10_75" in out[1] and "550 lux" in out[1] and "3 frames" in out[1]
    assert "sponge_0_50" in out[2] and "350 lux" in out[2]
    assert out[3] == "1 problem:"
    assert (
        out[4]
        == f"  {dataset / 'sponge_0_50' / 'test.txt'}:2: force 'oops' is not a number: '2,oops,0'"
    )


def test_check_missing_folder_exits_2(tmp_path, capsys):
    assert run(["data", "check", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_index_writes_frames_in_time_order(dataset, tmp_path, capsys):
    out = tmp_path / "out" / "index.csv"
    assert run(["data", "index", str(dataset), "--csv", str(out)]) == 0
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["condition", "object", "angle", "lux", "frame", "path", "force"]
    assert [r[0] for r in rows[1:]] == ["paper cup_10_75"] * 3 + ["sponge_0_50"]
    assert [int(r[4]) for r in rows[1:]] == [1, 2, 10, 1]
    assert [float(r[6]) for r in rows[1:]] == [-0.01, 0.5, 1.5, 0.25]
    assert rows[1][1:4] == ["papercup", "10", "550"]
    assert rows[3][5] == str(dataset / "paper cup_10_75" / "10.jpg")
    assert "wrote 4 frames of 2 conditions" in capsys.readouterr().out


def test_index_refuses_problems_and_accepts_gaps_on_request(dataset, tmp_path, capsys):
    (dataset / "sponge_0_50" / "2.jpg").write_bytes(
        (dataset / "sponge_0_50" / "1.jpg").read_bytes()
    )
    out = tmp_path / "index.csv"
    assert run(["data", "index", str(dataset), "--csv", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{dataset / 'sponge_0_50' / '2.jpg'}: image has no label in test.txt" in err
    assert not out.exists()

    assert run(["data", "index", str(dataset), "--csv", str(out), "--allow-gaps"]) == 0
    assert len(out.read_text().splitlines()) == 1 + 4

    (dataset / "sponge_0_50" / "test.txt").write_text("1,nan,0\n")
    assert run(["data", "index", str(dataset), "--csv", str(out), "--allow-gaps"]) == 1
    assert "test.txt:1: force 'nan' is not a finite number" in capsys.readouterr().err


def test_synth_then_check(tmp_path, capsys):
    out = tmp_path / "syn"
    argv = ["data", "synth", "--out", str(out), "--profile", "smoke", "--image-size", "48"]
    assert run([*argv, "--seed", "2"]) == 0
    assert "wrote 640 frames of 8 conditions" in capsys.readouterr().out
    meta = json.loads((out / "meta.json").read_text())
    assert (meta["spec"]["seed"], meta["spec"]["image_size"]) == (2, 48)
    assert cv2.imread(str(out / "tube_20_75" / "80.jpg")).shape == (48, 48, 3)

    assert run(["data", "check", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["n_conditions"], summary["n_frames"], summary["problems"]) == (8, 640, [])

    # Another seed into the same folder would overwrite a different dataset: refused.
    assert run([*argv, "--seed", "3"]) == 1
    assert "refusing" in capsys.readouterr().err


def test_check_names_an_unreadable_frame_and_exits_1(dataset, capsys, monkeypatch):
    # Tests run as root, who can read a chmod 000 file: make `open` refuse it instead (the
    # image checks open the frames).
    from bench.data import images

    denied = str(dataset / "sponge_0_50" / "1.jpg")
    real_open = open

    def guarded_open(file, *args, **kwargs):
        if str(file) == denied:
            raise PermissionError(13, "Permission denied", denied)
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(images, "open", guarded_open, raising=False)
    assert run(["data", "check", str(dataset), "--json"]) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_frames"] == 3
    assert summary["problems"] == [
        {
            "path": denied,
            "line": None,
            "message": "image cannot be read: PermissionError: Permission denied",
        }
    ]
    assert run(["data", "check", str(dataset)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[3:] == [
        "1 problem:",
        f"  {denied}: image cannot be read: PermissionError: Permission denied",
    ]
    assert run(["data", "index", str(dataset), "--csv", str(dataset / "i.csv")]) == 1
    assert f"{denied}: image cannot be read: PermissionError" in capsys.readouterr().err


def test_check_lists_warnings_after_problems_and_they_keep_exit_0(dataset, capsys):
    gray = cv2.imencode(".jpg", np.full((8, 8), 50, np.uint8))[1].tobytes()
    (dataset / "sponge_0_50" / "1.jpg").write_bytes(gray)
    assert run(["data", "check", str(dataset), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    folder = str(dataset / "sponge_0_50")
    message = "1 frame is grayscale (a single-channel JPEG or three equal channels): 1.jpg"
    assert summary["problems"] == []
    assert summary["warnings"] == [
        {
            "kind": "grayscale",
            "path": folder,
            "message": message,
            "n_files": 1,
            "files": [f"{folder}/1.jpg"],
        }
    ]
    assert run(["data", "check", str(dataset)]) == 0
    assert capsys.readouterr().out.splitlines()[3:] == [
        "no problems",
        "1 warning:",
        f"  {folder}: {message}",
    ]

    (dataset / "sponge_0_50" / "test.txt").write_text("1,0.25,0\n2,oops,0\n")
    assert run(["data", "check", str(dataset)]) == 1
    assert capsys.readouterr().out.splitlines()[3:] == [
        "1 problem:",
        f"  {folder}/test.txt:2: force 'oops' is not a number: '2,oops,0'",
        "1 warning:",
        f"  {folder}: {message}",
    ]


def test_check_prints_a_file_name_that_is_not_utf8(dataset, capsys):
    bad = os.fsdecode(b"tube\xff_0_75")  # os.scandir gives 'tube\udcff_0_75'
    (dataset / bad).mkdir()
    assert run(["data", "check", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert f"  {dataset}/tube\\xff_0_75: folder 'tube\\udcff_0_75': unknown object" in out
