"""The code fingerprint covers exactly the code that can change a run's result."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bench.lifecycle.fingerprint import PROJECT_ROOT, code_files, code_version

#: Files that hold a step deciding a run's numbers: the optimiser and normalisation fitting
#: (train), autocast and memory format (runtime), the logged timings (timing), metrics, the
#: data pipeline, the model contract and the model itself.
COVERED = (
    "bench/recipe/train.py",
    "bench/recipe/prepare.py",
    "bench/recipe/checkpoint.py",
    "bench/recipe/kernels.py",
    "bench/recipe/runtime.py",
    "bench/recipe/timing.py",
    "bench/recipe/evaluate.py",
    "bench/recipe/config.py",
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
    "bench/lifecycle/figures.py",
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
    assert _edited(copy_root, "bench/recipe/train.py", addition) == code_version(
        "tdl_simplified", root=copy_root
    )


def test_a_docstring_edit_keeps_the_fingerprint_and_a_statement_does_not(copy_root):
    path = copy_root / "bench/recipe/train.py"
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


# --- the code alone: neither where it lies nor the words it says ---------------------------


@pytest.fixture
def fresh_root(tmp_path) -> Path:
    for package in ("bench", "tdl", "baselines"):
        shutil.copytree(PROJECT_ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    return tmp_path


def _replace(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new))


def test_a_moved_module_keeps_the_fingerprint(fresh_root):
    # bench/data/windows.py moves into a new package, every import that names it follows and
    # the import sorter puts each import where the new path sorts: the code is the same.
    base = code_version("tdl_simplified", root=fresh_root)
    package = fresh_root / "bench" / "data" / "frames"
    package.mkdir()
    (package / "__init__.py").write_text('"""Frames and their windows."""\n')
    (fresh_root / "bench/data/windows.py").rename(package / "windows.py")
    for path in fresh_root.rglob("*.py"):
        if "bench.data.windows" in path.read_text():
            _replace(path, "bench.data.windows", "bench.data.frames.windows")
    sorter = subprocess.run([sys.executable, "-m", "ruff", "check", "--select", "I", "--fix",
                             "--quiet", "--no-cache", str(fresh_root)], capture_output=True)  # fmt: skip
    assert sorter.returncode == 0, sorter.stdout + sorter.stderr
    assert "bench/data/frames/windows.py" in code_files("tdl_simplified", root=fresh_root)
    assert code_version("tdl_simplified", root=fresh_root) == base


@pytest.mark.parametrize(
    ("relative", "old", "new"),
    [
        (
            "bench/recipe/prepare.py",
            "a 10-fold split needs at least 10",
            "ten folds need ten targets",
        ),
        (
            "bench/recipe/config.py",
            'help="Adam\'s learning rate"',
            'help="the learning rate of Adam"',
        ),
        ("bench/data/layout.py", '"folder holds no images N.jpg"', '"no N.jpg image here"'),
        ("bench/contract.py", "must be", "has to be"),
    ],
    ids=["error", "help text", "data problem", "contract messages"],
)
def test_reworded_text_keeps_the_fingerprint(fresh_root, relative, old, new):
    base = code_version("tdl_simplified", root=fresh_root)
    _replace(fresh_root / relative, old, new)
    assert code_version("tdl_simplified", root=fresh_root) == base


@pytest.mark.parametrize(
    ("relative", "old", "new"),
    [
        ("bench/recipe/config.py", "MAX_WINDOW = 32", "MAX_WINDOW = 33"),
        ("bench/recipe/train.py", "def build_optimizer(config: RunConfig, model: nn.Module)",
         "def build_optimizer(config: RunConfig, net: nn.Module)"),
        ("bench/recipe/evaluate.py", "max_lag: int = 20", "max_lag: int = 21"),
        ("bench/recipe/train.py", "weight_decay=config.weight_decay)",
         "weight_decay=2 * config.weight_decay)"),
    ],
    ids=["constant", "renamed argument", "argument default", "operator"],
)  # fmt: skip
def test_a_changed_number_name_or_operator_moves_the_fingerprint(fresh_root, relative, old, new):
    base = code_version("tdl_simplified", root=fresh_root)
    _replace(fresh_root / relative, old, new)
    assert code_version("tdl_simplified", root=fresh_root) != base


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ('profiles=_every(1e-3)', 'profiles=_every(3e-4)'),
        ('profiles={"smoke": 2, "quick": 12, "paper": 200}',
         'profiles={"smoke": 2, "quick": 24, "paper": 200}'),
        ('help="Adam\'s weight decay",\n            default=0.0)',
         'help="Adam\'s weight decay",\n            default=1e-4)'),
    ],
    ids=["every profile's lr", "quick's budget", "a setting's default"],
)  # fmt: skip
def test_a_settings_value_keeps_the_fingerprint(fresh_root, old, new):
    """A profile's value of a setting, or its default, reaches a run's hash as the run's own
    value (every run setting is a field of the configuration hash), not as code: choosing
    quick's budget from its budget curve stales the quick runs alone, not the reference runs
    that chose it."""
    base = code_version("tdl_simplified", root=fresh_root)
    _replace(fresh_root / "bench/recipe/config.py", old, new)
    assert code_version("tdl_simplified", root=fresh_root) == base


def test_every_setting_that_decides_a_run_is_hashed_as_a_value():
    """The rule above holds because each setting with a value is a configuration field the
    hash covers, or one of the settings that choose runs rather than decide one: the
    synthetic dataset (hashed through the data's name and content), the seeds a table
    reports, and the budgets a reference run trains to and is read at (its epochs and
    budgets)."""
    from bench.recipe.config import NOT_HASHED, REQUIRED, SETTINGS, RunConfig

    hashed = {f.name for f in dataclasses.fields(RunConfig)} - NOT_HASHED
    valued = {name for name, s in SETTINGS.items() if s.profiles is not None
              or s.default is not REQUIRED}  # fmt: skip
    assert valued - hashed - NOT_HASHED == {"synth", "seeds", "reference_budgets"}
