"""`bench data import`: a generated recording (video + 1 kHz force log on a shifted clock).

The video shows a bright square whose side follows a known force curve with two pauses (so
the motion energy has structure that no shift of a sine would reproduce); the force log
samples the same curve at 1 kHz on a clock that is OFFSET seconds behind the video's
(video time = force time + OFFSET).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.cli import main
from bench.data.importer import probe_video

FPS = 30
N_FRAMES = 90
SIZE = 64
OFFSET = 0.4  # video time = force time + OFFSET
PERIOD = 1 / FPS
PAUSES = ((0.8, 1.3), (2.1, 2.4))  # video seconds where the press holds still
CONDITION = "sponge_10_75"


def phase(t: np.ndarray) -> np.ndarray:
    """Video time minus the pauses before it: the press advances only outside PAUSES."""
    t = np.asarray(t, dtype=np.float64)
    held = sum(np.clip(t - start, 0, end - start) for start, end in PAUSES)
    return t - held


def force(t: np.ndarray) -> np.ndarray:
    """The force (N) at video time t: 2 + 1.5 sin(2 pi 0.5 phase)."""
    return 2 + 1.5 * np.sin(2 * np.pi * 0.5 * phase(t))


def frame_times() -> np.ndarray:
    return np.arange(N_FRAMES) / FPS


def render(f: float) -> np.ndarray:
    """A white square on grey, side 12 + 12 (f - 0.5) pixels, anti-aliased (sub-pixel sizes)."""
    half = (12 + 12 * (f - 0.5)) / 2
    centre = np.arange(SIZE) + 0.5 - SIZE / 2
    cover = np.clip(half - np.abs(centre) + 0.5, 0, 1)
    image = 40 + 200 * np.outer(cover, cover)
    return np.repeat(image.round().astype(np.uint8)[:, :, None], 3, axis=2)


def write_video(path: Path) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (SIZE, SIZE))
    assert writer.isOpened()
    for f in force(frame_times()):
        writer.write(render(float(f)))
    writer.release()


def write_log(
    path: Path, first: float, last: float, offset: float = OFFSET, noise: float = 0.0
) -> None:
    """Force samples at 1 kHz covering video time first..last, on the force clock.

    Sample k is at force time (first - offset) + k ms, so every pause boundary (a kink of the
    curve, on the 1 ms grid of video time) falls on a sample and linear interpolation is
    exact to the curve's curvature there.
    """
    n = round((last - first) * 1000) + 1
    video_time = first + np.arange(n) / 1000
    values = force(video_time) + np.random.default_rng(0).normal(0, noise, n)
    rows = [f"{t:.6f},{f:.9f}" for t, f in zip(video_time - offset, values)]
    path.write_text("t,fz\n" + "\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> dict[str, Path]:
    """video.mp4, a log covering video time -1..4 s, one covering only 0.51..2.49 s."""
    root = tmp_path_factory.mktemp("recording")
    write_video(root / "video.mp4")
    write_log(root / "forces.csv", -1.0, 4.0)
    write_log(root / "short.csv", 0.51, 2.49)
    return {"root": root, "video": root / "video.mp4", "forces": root / "forces.csv"}


def bench_import(video: Path, forces: Path, out: Path, *extra: str) -> int:
    argv = ["data", "import", "--video", str(video), "--forces", str(forces)]
    condition = ["--object", "sponge", "--angle", "10", "--lux", "550", "--out", str(out)]
    return main([*argv, *condition, *extra])


def read_labels(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = [line.split(",") for line in (folder / "test.txt").read_text().splitlines()]
    assert all(len(r) == 3 and r[2] == "0" for r in rows)
    return np.array([int(r[0]) for r in rows]), np.array([float(r[1]) for r in rows])


def test_container_times_of_an_mp4v_file_are_i_over_fps(recording):
    """What OpenCV reports here, and what the importer then uses as frame times."""
    source = probe_video(recording["video"])
    assert source.time_source == "container" and source.nominal_fps == FPS
    np.testing.assert_allclose(source.times, frame_times(), atol=1e-9)
    assert len(source.energy) == N_FRAMES - 1 and source.energy.max() > 0


@pytest.mark.parametrize("timing", [(), ("--fps", str(FPS))], ids=["container", "fps"])
def test_import_forces_equal_the_curve_and_data_check_passes(recording, tmp_path, timing, capsys):
    out = tmp_path / "data"
    offset = ("--offset", str(OFFSET))
    assert bench_import(recording["video"], recording["forces"], out, *offset, *timing) == 0
    folder = out / CONDITION
    numbers, forces = read_labels(folder)
    assert numbers.tolist() == list(range(1, N_FRAMES + 1))
    assert np.abs(forces - force(frame_times())).max() < 1e-3
    assert sorted(p.name for p in folder.glob("*.jpg")) == sorted(f"{n}.jpg" for n in numbers)
    assert [p.name for p in out.iterdir()] == [CONDITION]  # no staging folder left behind

    record = json.loads((folder / "import.json").read_text())
    assert record["offset"] == {
        "seconds": OFFSET,
        "convention": "video time = force time + offset",
        "mode": "given",
        "peak": None,
    }
    assert record["time_source"] == ("fps" if timing else "container")
    assert record["frames"]["in_source"] == record["frames"]["written"] == N_FRAMES
    assert record["source"] == {"kind": "video", "path": str(recording["video"].absolute())}
    assert "wrote 90 frames" in capsys.readouterr().out

    assert main(["data", "check", str(out)]) == 0
    assert "no problems" in capsys.readouterr().out


@pytest.mark.parametrize("offset", [OFFSET, -1.3])
def test_offset_auto_recovers_the_offset_within_a_frame_period(recording, tmp_path, offset, capsys):
    forces = tmp_path / "noisy.csv"
    write_log(forces, -1.0, 4.0, offset=offset, noise=0.02)  # a load cell's noise, 20 mN
    out = tmp_path / "data"
    assert bench_import(recording["video"], forces, out, "--offset", "auto") == 0
    printed = capsys.readouterr().out
    assert "offset auto:" in printed and "normalised correlation peak" in printed
    record = json.loads((out / CONDITION / "import.json").read_text())["offset"]
    assert record["mode"] == "auto"
    assert abs(record["seconds"] - offset) < PERIOD / 4  # measured: within 1 ms
    assert record["peak"] > 0.8


def test_out_of_span_frames_are_refused_then_dropped_with_trim(recording, tmp_path, capsys):
    short = recording["root"] / "short.csv"  # covers video time 0.51 .. 2.49 s
    out = tmp_path / "data"
    times = frame_times()
    inside = (times >= 0.51 - 1e-9) & (times <= 2.49 + 1e-9)
    before, after = int((times < 0.51).sum()), int((times > 2.49).sum())

    assert bench_import(recording["video"], short, out, "--offset", str(OFFSET)) == 2
    err = capsys.readouterr().err
    assert f"{before + after} of {N_FRAMES} frames lie outside the force log's time span" in err
    assert f"{before} before it (frames 1..{before}, video time 0.000 .. " in err
    assert f"{after} after it (frames {N_FRAMES - after + 1}..{N_FRAMES}" in err
    assert "--trim" in err and "Traceback" not in err
    assert not out.exists()

    assert bench_import(recording["video"], short, out, "--offset", str(OFFSET), "--trim") == 0
    numbers, forces = read_labels(out / CONDITION)
    assert numbers.tolist() == list(range(1, int(inside.sum()) + 1))  # renumbered 1..N
    assert np.abs(forces - force(times[inside])).max() < 1e-3
    record = json.loads((out / CONDITION / "import.json").read_text())["frames"]
    assert record["first_source_frame"] == before + 1 and record["written"] == inside.sum()
    assert (record["dropped_before"], record["dropped_after"]) == (before, after)
    assert main(["data", "check", str(out)]) == 0


def test_frames_and_timestamps_give_the_same_condition_as_the_video(recording, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    capture = cv2.VideoCapture(str(recording["video"]))
    lines = ["frame,time"]
    for i, t in enumerate(frame_times()):
        ok, image = capture.read()
        assert ok
        cv2.imwrite(str(frames / f"img_{i:04d}.png"), image)  # lossless: the same pixels
        lines.append(f"img_{i:04d}.png,{float(t)!r}")
    capture.release()
    (tmp_path / "stamps.csv").write_text("\n".join(lines) + "\n")

    by_video, by_frames = tmp_path / "a", tmp_path / "b"
    offset = ("--offset", str(OFFSET))
    assert bench_import(recording["video"], recording["forces"], by_video, *offset) == 0
    condition = ["--object", "sponge", "--angle", "10", "--lux", "550", "--out", str(by_frames)]
    source = ["--frames", str(frames), "--timestamps", str(tmp_path / "stamps.csv")]
    assert (
        main(["data", "import", *source, "--forces", str(recording["forces"]), *condition, *offset])
        == 0
    )
    a, b = by_video / CONDITION, by_frames / CONDITION
    assert (a / "test.txt").read_text() == (b / "test.txt").read_text()
    for n in range(1, N_FRAMES + 1):
        assert (a / f"{n}.jpg").read_bytes() == (b / f"{n}.jpg").read_bytes()
    assert json.loads((b / "import.json").read_text())["time_source"] == "timestamps"


# --- refusals: exit 2, a message naming the file / line / column / argument, nothing written


def refused(capsys, code: int, out: Path, *needles: str) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("bench data import: refused: ") and "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    assert not out.exists()
    return err


def test_non_monotonic_time_names_the_line(recording, tmp_path, capsys):
    lines = recording["forces"].read_text().splitlines()
    lines[101], lines[102] = lines[102], lines[101]  # data rows 101 and 102: lines 102, 103
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "data"
    code = bench_import(recording["video"], bad, out)
    t102, t103 = (float(lines[i].split(",")[0]) for i in (101, 102))  # as the file has them
    needle = (
        f"--forces {bad}: line 103, column 't': time {t103!r} is not after {t102!r} on line 102"
    )
    refused(capsys, code, out, needle)


@pytest.mark.parametrize(
    ("column", "value", "what"),
    [(0, "abc", "'abc' is not a number"), (1, "nan", "'nan' is not a finite number")],
)
def test_bad_numbers_name_the_line_and_column(recording, tmp_path, capsys, column, value, what):
    lines = recording["forces"].read_text().splitlines()
    fields = lines[49].split(",")
    fields[column] = value
    lines[49] = ",".join(fields)  # line 50 of the file (the header is line 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "data"
    name = ("t", "fz")[column]
    code = bench_import(recording["video"], bad, out)
    refused(capsys, code, out, f"--forces {bad}: line 50, column {name!r}: {what}")


def test_a_missing_column_lists_the_columns_found(recording, tmp_path, capsys):
    out = tmp_path / "data"
    code = bench_import(recording["video"], recording["forces"], out, "--force-column", "force")
    refused(capsys, code, out, "no column 'force'; the columns found are 't', 'fz'")


def no_frames(path: Path) -> None:
    """An mp4v file that was opened and closed with no frame written."""
    cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (SIZE, SIZE)).release()


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda p: p.write_bytes(b""), "file is empty (0 bytes)"),
        (no_frames, "OpenCV cannot open it as a video"),
        (lambda p: p.write_bytes(b"not a video" * 100), "OpenCV cannot open it as a video"),
    ],
    ids=["zero-bytes", "no-frames", "junk"],
)
def test_unreadable_or_empty_video_is_named(recording, tmp_path, capsys, make, needle):
    video = tmp_path / "broken.mp4"
    make(video)
    out = tmp_path / "data"
    code = bench_import(video, recording["forces"], out)
    refused(capsys, code, out, f"--video {video}: {needle}")


def test_a_missing_video_is_named(recording, tmp_path, capsys):
    out = tmp_path / "data"
    code = bench_import(tmp_path / "nowhere.mp4", recording["forces"], out)
    refused(capsys, code, out, f"--video {tmp_path / 'nowhere.mp4'}: file does not exist")


@pytest.mark.parametrize(
    ("flag", "value", "needle"),
    [
        ("--lux", "500", "--lux '500': not a lux level of the layout; expected 350 (code 50)"),
        (
            "--object",
            "cup",
            "--object 'cup': not an object of the layout; expected one of "
            "papercup, sponge, stapler, tube",
        ),  # fmt: skip
        ("--angle", "10.5", "--angle '10.5': the layout cannot read it"),
        ("--angle", "91", "--angle '91': the layout cannot read it"),
    ],
)
def test_condition_arguments_are_checked_against_the_layout(
    recording, tmp_path, capsys, flag, value, needle
):
    out = tmp_path / "data"
    argv = ["data", "import", "--video", str(recording["video"])]
    argv += ["--forces", str(recording["forces"]), "--out", str(out)]
    condition = {"--object": "sponge", "--angle": "10", "--lux": "550", flag: value}
    for key, text in condition.items():
        argv += [key, text]
    refused(capsys, main(argv), out, needle)


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        (
            "frame,time\na.png,0\nmissing.png,0.1\n",
            "line 3: frame file {folder}/missing.png does not exist",
        ),
        (
            "frame,time\na.png,0.1\nb.png,0.1\n",
            "line 3, column 'time': time 0.1 is not after 0.1 on line 2",
        ),
        (
            "file,seconds\na.png,0\n",
            "no column 'frame', 'time'; the columns found are 'file', 'seconds'",
        ),
    ],
    ids=["missing-file", "time-not-increasing", "columns"],
)
def test_timestamps_refusals_name_the_line(recording, tmp_path, capsys, rows, needle):
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(folder / name), render(2.0))
    stamps = tmp_path / "stamps.csv"
    stamps.write_text(rows)
    out = tmp_path / "data"
    argv = ["data", "import", "--frames", str(folder), "--timestamps", str(stamps)]
    argv += ["--forces", str(recording["forces"]), "--object", "tube", "--angle", "0"]
    code = main([*argv, "--lux", "350", "--out", str(out)])
    refused(capsys, code, out, f"--timestamps {stamps}: " + needle.format(folder=folder))


def test_paper_cup_is_written_as_papercup(recording, tmp_path):
    out = tmp_path / "data"
    argv = ["data", "import", "--video", str(recording["video"]), "--forces"]
    argv += [str(recording["forces"]), "--object", "Paper Cup", "--angle", "0", "--lux", "750"]
    assert main([*argv, "--out", str(out), "--offset", str(OFFSET)]) == 0
    assert [p.name for p in out.iterdir()] == ["papercup_0_100"]


def test_an_existing_condition_is_not_overwritten(recording, tmp_path, capsys):
    out = tmp_path / "data"
    offset = ("--offset", str(OFFSET))
    assert bench_import(recording["video"], recording["forces"], out, *offset) == 0
    before = (out / CONDITION / "test.txt").read_text()
    capsys.readouterr()
    code = bench_import(recording["video"], recording["forces"], out, *offset, "--fps", "25")
    err = capsys.readouterr().err
    assert code == 2 and "already exists and is not empty; refusing to overwrite it" in err
    assert str(out / CONDITION) in err
    assert (out / CONDITION / "test.txt").read_text() == before
