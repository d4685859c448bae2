"""The code fingerprint covers exactly the code that can change a run's result."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bench.fingerprint import PROJECT_ROOT, code_files, code_version

#: Files that hold a step deciding a run's numbers: the optimiser and normalisation fitting
#: (train), autocast and memory format (runtime), the logged timings (timing), metrics, the
#: data pipeline, the model contract and the model itself.
COVERED = (
    "bench/train.py",
    "bench/runtime.py",
    "bench/timing.py",
    "bench/evaluate.py",
    "bench/config.py",
    "bench/registry.py",
    "bench/contract.py",
    "bench/data/normalize.py",
    "bench/data/augment.py",
    "bench/data/loader.py",
    "bench/data/cache.py",
    "bench/data/splits.py",
    "bench/data/windows.py",
    "bench/data/layout.py",
    "tdl/network.py",
)
#: Orchestration and presentation: editing them must not invalidate any run.
NOT_COVERED = (
    "bench/lifecycle/harness.py",
    "bench/store/tracking.py",
    "bench/cli.py",
    "bench/figures.py",
    "bench/commands/perf.py",
    "bench/tables/__init__.py",
    "baselines/frame_cnn.py",  # another model's file
)


@pytest.fixture(scope="module")
def copy_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("code")
    for package in ("bench", "tdl", "baselines"):
        shutil.copytree(
            PROJECT_ROOT / package, root / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    return root


#: A statement: it changes what the module does (binds a name).
STATEMENT = b"\n_fingerprint_probe = 1\n"


def _edited(root: Path, relative: str, addition: bytes = STATEMENT) -> str:
    path = root / relative
    original = path.read_bytes()
    path.write_bytes(original + addition)
    try:
        return code_version("tdl_simplified", root=root)
    finally:
        path.write_bytes(original)


def test_copy_hashes_like_the_project(copy_root):
    assert code_version("tdl_simplified", root=copy_root) == code_version("tdl_simplified")


@pytest.mark.parametrize("relative", COVERED)
def test_editing_a_covered_file_changes_the_fingerprint(copy_root, relative):
    assert relative in code_files("tdl_simplified", root=copy_root)
    assert _edited(copy_root, relative) != code_version("tdl_simplified", root=copy_root)


@pytest.mark.parametrize("relative", NOT_COVERED)
def test_editing_orchestration_keeps_the_fingerprint(copy_root, relative):
    assert (copy_root / relative).exists(), relative
    assert _edited(copy_root, relative) == code_version("tdl_simplified", root=copy_root)


def test_synthetic_generator_is_left_to_the_data_hash(copy_root):
    covered = code_files("tdl_simplified", root=copy_root)
    assert not [f for f in covered if f.startswith("bench/data/synth")]


def test_a_model_covers_the_shared_modules_it_imports():
    # resnet50_lstm lives in cnn_lstm.py, which builds on frame_cnn.py's backbones.
    files = code_files("resnet50_lstm")
    assert {"baselines/cnn_lstm.py", "baselines/frame_cnn.py", "bench/contract.py"} <= set(files)
    assert "tdl/network.py" not in files


@pytest.mark.parametrize(
    "addition",
    [b"\n# a comment\n", b"\n\n\n", b"  # trailing comment\n"],
    ids=["comment", "blank lines", "trailing comment"],
)
def test_a_comment_or_layout_edit_keeps_the_fingerprint(copy_root, addition):
    assert _edited(copy_root, "bench/train.py", addition) == code_version(
        "tdl_simplified", root=copy_root
    )


def test_a_docstring_edit_keeps_the_fingerprint_and_a_statement_does_not(copy_root):
    path = copy_root / "bench/train.py"
    original = path.read_text()
    base = code_version("tdl_simplified", root=copy_root)
    docstring = original.split('"""', 2)[1]
    try:
        path.write_text(original.replace(docstring, docstring + " Reworded.", 1))
        assert code_version("tdl_simplified", root=copy_root) == base
        # Reformatting a call over several lines is layout too.
        path.write_text(
            original.replace(
                "def seed_everything(seed: int) -> None:",
                "def seed_everything(\n    seed: int,\n) -> None:",
            )
        )
        assert code_version("tdl_simplified", root=copy_root) == base
        path.write_text(original.replace("MSELoss()", "L1Loss()", 1))
        assert code_version("tdl_simplified", root=copy_root) != base
    finally:
        path.write_text(original)
