"""The reader of the real layout: every quirk it must cope with, every problem it must name."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.commands.data import check_summary, warning_json
from bench.data import images, layout
from bench.data.images import inspect_jpeg
from bench.data.labels import parse_labels, read_labels
from bench.data.layout import FRAME_COLUMNS, load_dataset, parse_condition_name, scan_dataset
from bench.data.problems import DatasetError, Problem


def jpeg_bytes(value: int = 128, size: int = 8) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((size, size, 3), value, np.uint8))
    assert ok
    return data.tobytes()


def make_condition(
    root: Path,
    name: str,
    forces: dict[int, float],
    *,
    images: list[int] | None = None,
    label_text: str | None = None,
    newline: str = "\n",
) -> Path:
    """A condition folder with N.jpg for `images` (default: the labelled frames)."""
    folder = root / name
    folder.mkdir(parents=True)
    for frame in forces if images is None else images:
        (folder / f"{frame}.jpg").write_bytes(jpeg_bytes(frame % 256))
    if label_text is None:
        label_text = "".join(f"{n},{f},0.001{newline}" for n, f in forces.items())
    (folder / "test.txt").write_bytes(label_text.encode())
    return folder


# Every test in its own folder, with its own cache (and store), made as it is used.
pytestmark = pytest.mark.usefixtures("new_store")


# --- condition names -------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, expected",
    [
        ("papercup_10_75", ("papercup", 10, 550)),
        ("paper cup_0_50", ("papercup", 0, 350)),
        ("Paper Cup_20_100", ("papercup", 20, 750)),
        ("paper_cup_30_70", ("papercup", 30, 550)),
        ("SPONGE_0_70", ("sponge", 0, 550)),
        ("stapler_30_50", ("stapler", 30, 350)),
        ("tube_20_100", ("tube", 20, 750)),
    ],
)
def test_parse_condition_name(name, expected):
    assert parse_condition_name(name) == expected


@pytest.mark.parametrize(
    "name, words",
    [
        ("sponge_10", "does not parse"),
        ("notes", "does not parse"),
        ("rock_10_75", "unknown object 'rock'"),
        ("tube_10_60", "unknown illumination code 60"),
        ("tube_120_75", "angle 120"),
    ],
)
def test_parse_condition_name_errors_name_the_folder(name, words):
    with pytest.raises(ValueError) as err:
        parse_condition_name(name)
    assert repr(name) in str(err.value)
    assert words in str(err.value)


# --- a clean dataset with every quirk ------------------------------------------------------


def quirky_dataset(root: Path) -> Path:
    # CRLF line ends, a UTF-8 BOM, blank trailing lines, lines out of order, spaces.
    make_condition(
        root,
        "paper cup_10_75",
        {},
        images=[1, 2, 10],
        label_text="\ufeff10,1.5,0.2\r\n1, -0.00318538 ,0.00328883\r\n2,0.25,0\r\n\r\n\r\n",
    )
    make_condition(root, "sponge_0_50", {3: 0.5, 4: 0.75})
    make_condition(root, "papercup_0_100", {1: 2.0})
    for stray in ("Thumbs.db", ".DS_Store", "desktop.ini", ".hidden.jpg"):
        (root / stray).write_bytes(b"junk")
        (root / "sponge_0_50" / stray).write_bytes(b"junk")
    (root / ".git").mkdir()
    (root / "meta.json").write_text("{}")
    (root / "sponge_0_50" / "notes.txt").write_text("recorded on a Tuesday")
    return root


def test_quirky_dataset_reads_cleanly(tmp_path):
    index = scan_dataset(quirky_dataset(tmp_path / "data"), decode=True)
    assert index.problems == []
    # Conditions sorted by (object, angle, lux, name); "paper cup" is papercup.
    assert [(c.name, c.object, c.angle, c.lux) for c in index.conditions] == [
        ("papercup_0_100", "papercup", 0, 750),
        ("paper cup_10_75", "papercup", 10, 550),
        ("sponge_0_50", "sponge", 0, 350),
    ]
    frames = index.frames
    assert tuple(frames.columns) == FRAME_COLUMNS
    assert list(frames.index) == list(range(6))
    assert frames["condition"].tolist() == [
        "papercup_0_100",
        "paper cup_10_75",
        "paper cup_10_75",
        "paper cup_10_75",
        "sponge_0_50",
        "sponge_0_50",
    ]
    assert frames["frame"].tolist() == [1, 1, 2, 10, 3, 4]  # numeric: 2 before 10
    assert frames["force"].tolist() == [2.0, -0.00318538, 0.25, 1.5, 0.5, 0.75]
    assert frames["lux"].tolist() == [750, 550, 550, 550, 350, 350]
    assert frames["angle"].tolist() == [0, 10, 10, 10, 0, 0]
    assert frames["object"].tolist() == ["papercup"] * 4 + ["sponge"] * 2
    assert frames["path"].iloc[3] == str(tmp_path / "data" / "paper cup_10_75" / "10.jpg")
    assert frames["force"].dtype == np.float64
    assert frames["frame"].dtype == np.int64


def test_numeric_order_of_unpadded_frames(tmp_path):
    forces = {n: float(n) for n in (10, 2, 1, 100, 9)}
    make_condition(tmp_path, "tube_0_75", forces)
    index = load_dataset(tmp_path)
    assert index.frames["frame"].tolist() == [1, 2, 9, 10, 100]
    assert index.frames["force"].tolist() == [1.0, 2.0, 9.0, 10.0, 100.0]


def test_crlf_only_file_matches_lf_file(tmp_path):
    forces = {1: 0.1, 2: 0.2, 3: -0.3}
    make_condition(tmp_path / "a", "tube_0_75", forces, newline="\r\n")
    make_condition(tmp_path / "b", "tube_0_75", forces, newline="\n")
    a, b = load_dataset(tmp_path / "a"), load_dataset(tmp_path / "b")
    assert a.frames["force"].tolist() == b.frames["force"].tolist() == [0.1, 0.2, -0.3]


# --- problems, each located -------------------------------------------------------------


def only(problems: list[Problem], words: str) -> Problem:
    found = [p for p in problems if words in p.message]
    assert len(found) == 1, (words, [str(p) for p in problems])
    return found[0]


def test_label_line_problems_name_file_and_line(tmp_path):
    text = "1,0.5,0\n2,abc,0\n3,0.5\n4,nan,0\n5,inf,0\n6,0.1,0\nx,0.1,0\n6,0.2,0\n7,0.3,zz\n"
    folder = make_condition(
        tmp_path, "sponge_0_75", {}, images=[1, 2, 3, 4, 5, 6, 7], label_text=text
    )
    index = scan_dataset(tmp_path)
    label_path = str(folder / "test.txt")
    expected = {
        "force 'abc' is not a number": 2,
        "expected 3 comma-separated fields": 3,
        "force 'nan' is not a finite number": 4,
        "force 'inf' is not a finite number": 5,
        "frame number 'x' is not a non-negative integer": 7,
        "frame 6 is labelled twice (first on line 6)": 8,
        "dummy 'zz' is not a number": 9,
    }
    for words, line in expected.items():
        problem = only(index.problems, words)
        assert (problem.path, problem.line, problem.kind) == (label_path, line, "error")
        assert str(problem).startswith(f"{label_path}:{line}: ")
    assert len(index.problems) == len(expected)  # the bad lines are not also reported as gaps
    # Only frame 1 survives: 6 is ambiguous, the others have no valid label.
    assert index.frames["frame"].tolist() == [1]


def test_parse_labels_on_hand_made_text():
    labels = parse_labels("\ufeff4,-0.00318538,0.00328883\r\n\r\n2,1e-3,0\r\n", "x/test.txt")
    assert labels.forces == {4: -0.00318538, 2: 0.001}
    assert labels.lines == {4: 1, 2: 3}
    assert labels.problems == []


def test_image_problems(tmp_path):
    folder = make_condition(tmp_path, "tube_10_75", {n: 0.1 * n for n in range(1, 7)})
    (folder / "2.jpg").write_bytes(b"")
    (folder / "3.jpg").write_bytes(b"GIF89a garbage")
    (folder / "4.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    (folder / "05.jpg").write_bytes(jpeg_bytes())  # frame 5 twice: 5.jpg and 05.jpg
    (folder / "frame_6.jpg").write_bytes(jpeg_bytes())

    cheap = scan_dataset(tmp_path, decode=False)
    assert only(cheap.problems, "image is empty (0 bytes)").path == str(folder / "2.jpg")
    assert only(cheap.problems, "image is not a JPEG").path == str(folder / "3.jpg")
    assert not [p for p in cheap.problems if "does not decode" in p.message]  # needs decode
    dup = only(cheap.problems, "frame 5 has two images")
    assert dup.path == str(folder / "5.jpg") and "05.jpg" in dup.message
    assert only(cheap.problems, "image name is not N.jpg").path == str(folder / "frame_6.jpg")
    assert cheap.frames["frame"].tolist() == [1, 4, 6]

    full = scan_dataset(tmp_path, decode=True)
    broken = only(full.problems, "does not decode")
    assert (broken.path, broken.line) == (str(folder / "4.jpg"), None)
    assert full.frames["frame"].tolist() == [1, 6]
    assert all(p.kind == "error" for p in full.problems)


def test_gaps_are_located_and_marked(tmp_path):
    folder = make_condition(tmp_path, "stapler_20_100", {1: 0.0, 2: 0.1, 3: 0.2}, images=[1, 3, 4])
    index = scan_dataset(tmp_path)
    no_label = only(index.problems, "image has no label")
    assert (no_label.path, no_label.line, no_label.kind) == (str(folder / "4.jpg"), None, "gap")
    no_image = only(index.problems, "frame 2 has a label but no image")
    assert (no_image.path, no_image.line, no_image.kind) == (str(folder / "test.txt"), 2, "gap")
    assert index.frames["frame"].tolist() == [1, 3]

    with pytest.raises(DatasetError) as err:
        load_dataset(tmp_path)
    assert f"{folder / 'test.txt'}:2: frame 2 has a label but no image" in str(err.value)
    assert "--allow-gaps" in str(err.value)
    assert load_dataset(tmp_path, allow_gaps=True).frames["frame"].tolist() == [1, 3]


def test_allow_gaps_does_not_excuse_errors(tmp_path):
    make_condition(tmp_path, "tube_0_75", {1: 0.1}, images=[1, 2])
    (tmp_path / "tube_0_75" / "1.jpg").write_bytes(b"")
    with pytest.raises(DatasetError) as err:
        load_dataset(tmp_path, allow_gaps=True)
    assert [p.message for p in err.value.problems] == ["image is empty (0 bytes)"]


def test_folder_and_label_file_problems(tmp_path):
    make_condition(tmp_path, "tube_0_75", {1: 0.1})
    (tmp_path / "backup").mkdir()
    (tmp_path / "sponge_10_75").mkdir()
    (tmp_path / "sponge_10_75" / "1.jpg").write_bytes(jpeg_bytes())
    index = scan_dataset(tmp_path)
    bad_folder = only(index.problems, "does not parse as [object]_[degree]_[illumination]")
    assert (bad_folder.path, bad_folder.line) == (str(tmp_path / "backup"), None)
    missing = only(index.problems, "missing test.txt")
    assert missing.path == str(tmp_path / "sponge_10_75" / "test.txt")
    assert len(index.problems) == 2  # no flood of gaps for the unlabelled folder
    assert [c.name for c in index.conditions] == ["sponge_10_75", "tube_0_75"]
    assert index.frames["condition"].tolist() == ["tube_0_75"]


def test_dataset_without_conditions(tmp_path):
    (tmp_path / "Thumbs.db").write_bytes(b"x")
    index = scan_dataset(tmp_path)
    problem = only(index.problems, "no condition folders")
    assert problem.path == str(tmp_path)
    assert len(index.frames) == 0 and tuple(index.frames.columns) == FRAME_COLUMNS
    with pytest.raises(DatasetError):
        load_dataset(tmp_path)


def test_root_must_be_a_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        scan_dataset(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        scan_dataset(tmp_path / "file")


def test_dataset_error_lists_twenty_then_counts(tmp_path):
    problems = [Problem(f"/d/{i}.jpg", None, "image is empty (0 bytes)") for i in range(25)]
    message = str(DatasetError(problems, "/d"))
    assert message.splitlines()[0] == "25 problems in dataset /d:"
    assert "/d/19.jpg: image is empty" in message and "/d/20.jpg" not in message
    assert message.splitlines()[-1] == "  ... and 5 more"
    assert str(Problem("/d/test.txt", 3, "bad")) == "/d/test.txt:3: bad"


# --- summary and content hash -------------------------------------------------------------


def test_check_summary_shape(tmp_path):
    make_condition(tmp_path, "paper cup_10_75", {1: -0.5, 2: 1.25, 3: 0.0})
    make_condition(tmp_path, "tube_0_50", {1: 0.5}, images=[])
    summary = check_summary(scan_dataset(tmp_path))
    assert json.loads(json.dumps(summary)) == {
        "root": str(tmp_path),
        "n_conditions": 2,
        "n_frames": 3,
        "conditions": [
            {
                "name": "paper cup_10_75",
                "object": "papercup",
                "angle": 10,
                "lux": 550,
                "n_frames": 3,
                "force_min": -0.5,
                "force_max": 1.25,
            },
            {
                "name": "tube_0_50",
                "object": "tube",
                "angle": 0,
                "lux": 350,
                "n_frames": 0,
                "force_min": None,
                "force_max": None,
            },
        ],
        "problems": [
            {
                "path": str(tmp_path / "tube_0_50"),
                "line": None,
                "message": "folder holds no images N.jpg",
            },
            {
                "path": str(tmp_path / "tube_0_50" / "test.txt"),
                "line": 1,
                "message": "frame 1 has a label but no image",
            },
        ],
        "warnings": [],  # only a decoding scan (`bench data check`) looks for them
    }


def test_content_hash_is_memoised_and_follows_the_content(tmp_path):
    data = tmp_path / "data"
    folder = make_condition(data, "tube_0_75", {1: 0.1, 2: 0.2})
    index = load_dataset(data)
    first = index.content_hash()
    assert len(first) == 64 and first == load_dataset(data).content_hash()

    memo_files = list((tmp_path / "cache" / "hashes").glob("*.json"))
    assert len(memo_files) == 1
    memo = json.loads(memo_files[0].read_text())
    # A second call trusts the memo while sizes and mtimes are unchanged...
    memo_files[0].write_text(json.dumps({**memo, "content_hash": "memoised"}))
    assert index.content_hash() == "memoised"

    # ...and recomputes when a file changes (same size, new bytes, new mtime).
    (folder / "test.txt").write_text("1,0.1,0.001\n2,0.3,0.001\n")
    st = (folder / "test.txt").stat()
    os.utime(folder / "test.txt", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    changed = load_dataset(data).content_hash()
    assert changed not in (first, "memoised")
    (folder / "test.txt").write_text("1,0.1,0.001\n2,0.2,0.001\n")
    os.utime(folder / "test.txt", ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    assert load_dataset(data).content_hash() == first  # content, not timestamps


def test_content_hash_sees_a_content_swap_that_restores_mtimes(tmp_path):
    data = tmp_path / "data"
    folder = make_condition(data, "tube_0_75", {1: 0.1, 2: 0.2})
    a, b = folder / "1.jpg", folder / "2.jpg"
    bytes_a, bytes_b = a.read_bytes(), b.read_bytes()
    assert len(bytes_a) == len(bytes_b) and bytes_a != bytes_b  # same size, other pixels
    first = load_dataset(data).content_hash()
    before = {p: p.stat() for p in (a, b)}
    time.sleep(0.05)  # past the coarse clock the kernel stamps ctime with (a few ms)

    # Swap the contents, then put the mtimes back (what `touch -r` does).
    a.write_bytes(bytes_b)
    b.write_bytes(bytes_a)
    for p, st in before.items():
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    for p, st in before.items():  # a (path, size, mtime) key could not tell
        assert (p.stat().st_size, p.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
        assert p.stat().st_ctime_ns != st.st_ctime_ns
    swapped = load_dataset(data).content_hash()
    assert swapped != first
    for memo in (tmp_path / "cache" / "hashes").glob("*.json"):
        memo.unlink()
    assert load_dataset(data).content_hash() == swapped  # what a cold hash of the bytes says

    a.write_bytes(bytes_a)  # swapped back: the content, hence the hash, is the first one
    b.write_bytes(bytes_b)
    assert load_dataset(data).content_hash() == first


# --- unreadable files and folders (tests run as root, who reads anything: patch the reads) --


def deny(monkeypatch, *paths: Path) -> None:
    """`open` in bench.data.layout and bench.data.images (the folder scan and the image
    checks) and `os.scandir` raise PermissionError for `paths`."""
    denied = {str(p) for p in paths}
    real_open, real_scandir = open, os.scandir

    def guarded_open(file, *args, **kwargs):
        if str(file) in denied:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    def guarded_scandir(path="."):
        if str(path) in denied:
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr(layout, "open", guarded_open, raising=False)
    monkeypatch.setattr(images, "open", guarded_open, raising=False)
    monkeypatch.setattr(os, "scandir", guarded_scandir)


@pytest.mark.parametrize("decode", [False, True])
def test_unreadable_frame_label_file_and_folder_are_named(tmp_path, monkeypatch, decode):
    tube = make_condition(tmp_path, "tube_0_75", {1: 0.1, 2: 0.2, 3: 0.3})
    sponge = make_condition(tmp_path, "sponge_0_75", {1: 0.5})
    stapler = make_condition(tmp_path, "stapler_0_75", {1: 0.5})
    deny(monkeypatch, tube / "2.jpg", sponge / "test.txt", stapler)
    index = scan_dataset(tmp_path, decode=decode)
    assert [(p.path, p.line, p.message, p.kind) for p in index.problems] == [
        (str(sponge / "test.txt"), None, "label file cannot be read: "
         "PermissionError: Permission denied", "unreadable"),
        (str(stapler), None, "folder cannot be read: PermissionError: Permission denied",
         "unreadable"),
        (str(tube / "2.jpg"), None, "image cannot be read: PermissionError: Permission denied",
         "unreadable"),
    ]  # fmt: skip
    assert index.frames["frame"].tolist() == [1, 3]  # tube's readable frames only
    with pytest.raises(DatasetError) as err:
        load_dataset(tmp_path, allow_gaps=True, decode=decode)  # unreadable is never a gap
    assert f"{tube / '2.jpg'}: image cannot be read: PermissionError" in str(err.value)
    assert len(err.value.problems) == 3


def test_unreadable_dataset_folder_is_a_problem(tmp_path, monkeypatch):
    make_condition(tmp_path, "tube_0_75", {1: 0.1})
    deny(monkeypatch, tmp_path)
    index = scan_dataset(tmp_path)
    assert [(p.path, p.message, p.kind) for p in index.problems] == [
        (str(tmp_path), "dataset folder cannot be read: PermissionError: Permission denied",
         "unreadable"),
    ]  # fmt: skip
    with pytest.raises(DatasetError, match="dataset folder cannot be read"):
        load_dataset(tmp_path)


def test_content_hash_names_a_file_that_became_unreadable(tmp_path, monkeypatch):
    folder = make_condition(tmp_path, "tube_0_75", {1: 0.1, 2: 0.2})
    index = load_dataset(tmp_path)
    deny(monkeypatch, folder / "2.jpg")
    with pytest.raises(DatasetError) as err:
        index.content_hash()
    assert [(p.path, p.message, p.kind) for p in err.value.problems] == [
        (str(folder / "2.jpg"), "cannot be read: PermissionError: Permission denied", "unreadable")
    ]


# --- truncated and corrupt JPEGs -----------------------------------------------------------


def noisy_jpeg(seed: int = 0, width: int = 32, height: int = 32) -> bytes:
    image = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image)
    assert ok
    return data.tobytes()


def test_truncated_and_garbage_jpegs_are_problems_when_decoding(tmp_path):
    folder = make_condition(tmp_path, "tube_10_75", {1: 0.1, 2: 0.2, 3: 0.3, 4: 0.4})
    whole = noisy_jpeg()
    assert whole.endswith(b"\xff\xd9")
    (folder / "1.jpg").write_bytes(whole)
    (folder / "2.jpg").write_bytes(whole[: len(whole) // 2])
    garbage = b"\xff\xd8\xff" + np.random.default_rng(1).bytes(500)
    (folder / "3.jpg").write_bytes(garbage)
    (folder / "4.jpg").write_bytes(whole + b"\0" * 16)  # padding after FF D9 is harmless

    assert scan_dataset(tmp_path, decode=False).problems == []  # magic bytes only: fine
    index = scan_dataset(tmp_path, decode=True)
    assert [(p.path, p.message) for p in index.problems] == [
        (str(folder / "2.jpg"), "image is truncated: no end-of-image marker FF D9 after the "
         f"image data ({len(whole) // 2} bytes)"),
        (str(folder / "3.jpg"), "image does not decode as a JPEG (503 bytes)"),
    ]  # fmt: skip
    assert index.frames["frame"].tolist() == [1, 4]


def test_truncated_jpeg_is_refused_even_if_opencv_decodes_it(tmp_path, monkeypatch):
    # Some OpenCV builds decode a cut-off JPEG (the rest gray) with only a warning.
    folder = make_condition(tmp_path, "tube_10_75", {1: 0.1})
    (folder / "1.jpg").write_bytes(noisy_jpeg()[:-2])  # all but FF D9
    monkeypatch.setattr(cv2, "imdecode", lambda data, flags: np.zeros((8, 8, 3), np.uint8))
    problem = only(scan_dataset(tmp_path, decode=True).problems, "truncated")
    assert problem.path == str(folder / "1.jpg")


def test_inspect_jpeg_reads_size_and_channels_from_the_header():
    import io

    from PIL import Image

    for image in (np.zeros((40, 30, 3), np.uint8), np.zeros((12, 50), np.uint8)):
        data = cv2.imencode(".jpg", image)[1].tobytes()
        header = inspect_jpeg(data)
        pil = Image.open(io.BytesIO(data))
        assert header.size == pil.size == (image.shape[1], image.shape[0])
        assert header.channels == len(pil.getbands()) == (1 if image.ndim == 2 else 3)
        assert header.truncated is None and header.scan_found
    cut = cv2.imencode(".jpg", np.zeros((40, 30, 3), np.uint8))[1].tobytes()[:100]
    assert inspect_jpeg(cut).truncated == "ends inside its header (100 bytes)"


# --- warnings: unusual sizes, non-square and grayscale frames -----------------------------


def colour_jpeg(width: int, height: int) -> bytes:
    return cv2.imencode(".jpg", np.full((height, width, 3), (30, 90, 200), np.uint8))[1].tobytes()


def test_warnings_name_unusual_sizes_non_square_and_gray_frames(tmp_path):
    sponge = make_condition(tmp_path, "sponge_0_50", {n: 0.1 for n in range(1, 5)})
    stapler = make_condition(tmp_path, "stapler_0_50", {n: 0.1 for n in range(1, 4)})
    tube = make_condition(tmp_path, "tube_0_50", {n: 0.1 for n in range(1, 6)})
    for n in range(1, 5):
        (sponge / f"{n}.jpg").write_bytes(colour_jpeg(16, 16))
    for n in range(1, 4):
        (stapler / f"{n}.jpg").write_bytes(colour_jpeg(20, 20))
    for n in (1, 2):
        (tube / f"{n}.jpg").write_bytes(colour_jpeg(16, 16))
    (tube / "3.jpg").write_bytes(colour_jpeg(24, 16))  # 24 wide, 16 high
    (tube / "4.jpg").write_bytes(cv2.imencode(".jpg", np.full((16, 16), 77, np.uint8))[1])
    (tube / "5.jpg").write_bytes(jpeg_bytes(77, 16))  # three channels, all equal

    index = scan_dataset(tmp_path, decode=True)
    assert index.problems == []
    # 16x16: 4 sponge + 4 tube frames = 8, the usual size; 20x20: 3; 24x16: 1.
    assert [(w.kind, w.path, w.message, w.files) for w in index.warnings] == [
        ("size", str(stapler), "3 frames are 20x20 pixels (width x height), not the dataset's "
         "usual 16x16: 1.jpg, 2.jpg, 3.jpg", tuple(str(stapler / f"{n}.jpg") for n in (1, 2, 3))),
        ("size", str(tube), "1 frame is 24x16 pixels (width x height), not the dataset's usual "
         "16x16: 3.jpg", (str(tube / "3.jpg"),)),
        ("non-square", str(tube), "1 frame is 24x16 pixels (width x height), not square "
         "(squashed to square in the cache): 3.jpg", (str(tube / "3.jpg"),)),
        ("grayscale", str(tube), "2 frames are grayscale (a single-channel JPEG or three equal "
         "channels): 4.jpg, 5.jpg", (str(tube / "4.jpg"), str(tube / "5.jpg"))),
        ("condition-sizes", str(tmp_path), "conditions differ in frame size (width x height, "
         "aspect): 16x16 (1:1) in 2 conditions: sponge_0_50, tube_0_50; 20x20 (1:1) in 1 "
         "condition: stapler_0_50; the cache squashes every frame to a square", ()),
    ]  # fmt: skip
    assert scan_dataset(tmp_path, decode=False).warnings == []  # headers are read when decoding
    assert check_summary(index)["warnings"][1] == {
        "kind": "size",
        "path": str(tube),
        "message": index.warnings[1].message,
        "n_files": 1,
        "files": [str(tube / "3.jpg")],
    }


def test_many_warned_frames_are_counted_after_the_first_five(tmp_path):
    folder = make_condition(tmp_path, "tube_0_50", {n: 0.1 for n in range(1, 9)})
    for n in range(1, 9):
        (folder / f"{n}.jpg").write_bytes(colour_jpeg(24, 12))  # 2:1
    (warning,) = scan_dataset(tmp_path, decode=True).warnings  # all one size: no "size" one
    assert warning.kind == "non-square"
    assert warning.message == (
        "8 frames are 24x12 pixels (width x height), not square (squashed to square in the "
        "cache): 1.jpg, 2.jpg, 3.jpg, 4.jpg, 5.jpg, ... and 3 more"
    )
    assert warning_json(warning)["n_files"] == 8 and len(warning_json(warning)["files"]) == 5


# --- odd input the parsers must name, not crash on -----------------------------------------


def test_odd_label_lines_are_named_problems():
    text = (
        "1,0.5,0\n"
        f"{'9' * 5000},0.5,0\n"  # past int()'s 4,300-digit limit
        "1000000000,0.5,0\n"  # past 999,999,999
        "000000000000002,0.25,0\n"  # leading zeros are fine: frame 2
        "3,\u0661\u0662,0\n"  # Arabic-Indic digits: not a plain decimal
        "4,1_000,0\n"
        "5,0.5,0\x0b6,0.5,0\n"  # a vertical tab is no line end: one line, 5 fields
        "7,0.75,0\u2028"  # nor U+2028
    )
    labels = parse_labels(text, "t.txt")
    assert labels.forces == {1: 0.5, 2: 0.25, 7: 0.75}
    nines = "9" * 80 + "..."  # long text is cut at 80 characters in messages
    assert [(p.line, p.message) for p in labels.problems] == [
        (2, f"frame number {nines} is too large (at most 999,999,999): '{nines}'"),
        (3, "frame number 1000000000 is too large (at most 999,999,999): '1000000000,0.5,0'"),
        (5, "force '\u0661\u0662' is not a number: '3,\u0661\u0662,0'"),
        (6, "force '1_000' is not a number: '4,1_000,0'"),
        (7, "expected 3 comma-separated fields N,force,dummy, got 5: '5,0.5,0\\x0b6,0.5,0'"),
    ]


def test_label_file_that_is_not_utf8_names_byte_and_line():
    labels = read_labels(b"1,0.5,0\r\n2,0.5,0\r\n3,\xff0.5,0\n", "t.txt")
    assert [(p.line, p.message) for p in labels.problems] == [
        (3, "not UTF-8 text (invalid start byte at byte 20)")
    ]
    assert labels.undecodable and labels.forces == {}
    utf16 = read_labels("1,0.5,0\n".encode("utf-16"), "t.txt").problems[0].message
    assert (
        utf16
        == "not UTF-8 text (invalid start byte at byte 0) (it looks like UTF-16; save it as UTF-8)"
    )


def test_odd_frame_and_folder_names(tmp_path):
    folder = make_condition(tmp_path, "tube_0_75", {1: 0.1})
    (folder / f"{'1' * 25}.jpg").write_bytes(jpeg_bytes())  # past int64
    (folder / "\u0662.jpg").write_bytes(jpeg_bytes())  # an Arabic-Indic 2
    (tmp_path / "tube_\u0661\u0660_75").mkdir()
    index = scan_dataset(tmp_path)
    assert sorted(p.message for p in index.problems) == [
        "folder 'tube_١٠_75' does not parse as [object]_[degree]_[illumination] "
        "(e.g. 'papercup_10_75')",
        "frame number 1111111111111111111111111 is too large (at most 999,999,999)",
        "image name is not N.jpg (N an integer)",
    ]
    assert index.frames["frame"].tolist() == [1]
    with pytest.raises(ValueError, match="angle 0000000000000000000000100 is not in 0..90"):
        parse_condition_name("tube_0000000000000000000000100_75")
    assert parse_condition_name("tube_000000000000000000000010_0075") == ("tube", 10, 550)
