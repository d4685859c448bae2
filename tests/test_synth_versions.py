"""The synthetic dataset is the same, byte for byte, under another OpenCV release.

OpenCV 4.x and 5.x once drew different frames (their `remap` and `resize` differ); the
generator now draws with numpy and OpenCV only encodes the JPEGs (docs/architecture.md
"Synthetic data"). Here the smoke profile is generated, and every frame decoded as a run
decodes it (`bench.data.cache.decode_frame`), in two subprocesses: one with this
environment's OpenCV, one with another release installed by pip into a temporary folder put
first on PYTHONPATH.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

# Generates the smoke dataset into OUT/data with the OpenCV this interpreter finds, after
# checking it is the one expected, and saves every frame decoded (full size, and resized to
# 32 px as the frame cache does) into OUT/decoded.npz.
_GENERATE = """
import sys
from pathlib import Path

import cv2
import numpy as np

expected, out = sys.argv[1], Path(sys.argv[2])
assert cv2.__version__ == expected, f"OpenCV {cv2.__version__} from {cv2.__file__}, not {expected}"
from bench.data.cache import decode_frame
from bench.data.images import decode_jpeg
from bench.data.synth import SYNTH_PROFILES, generate

generate(out / "data", SYNTH_PROFILES["smoke"], progress=False)
arrays = {}
for path in sorted((out / "data").rglob("*.jpg")):
    key = path.relative_to(out / "data").as_posix().replace("/", "__")
    arrays[key + "__full"] = decode_jpeg(path.read_bytes())[0]
    arrays[key + "__32px"] = decode_frame(str(path), 32)
np.savez(out / "decoded.npz", **arrays)
print(cv2.__version__, cv2.__file__)
"""

# Messages of pip that mean the package index cannot be reached from here.
_OFFLINE = (
    "Failed to establish a new connection",
    "Temporary failure in name resolution",
    "Network is unreachable",
    "No matching distribution found",
    "Could not find a version that satisfies",
    "ConnectionError",
    "ReadTimeoutError",
    "ProxyError",
)


def _other_release() -> tuple[str, str]:
    """(the pip pin, its cv2.__version__) of a release of the other major version."""
    import cv2

    pin = "4.10.0.84" if cv2.__version__.startswith("5") else "5.1.0.95"
    return pin, ".".join(pin.split(".")[:3])


@pytest.fixture(scope="module")
def other_opencv(tmp_path_factory) -> tuple[Path, str]:
    """A folder holding another release of opencv-python-headless, and its version."""
    pin, version = _other_release()
    target = tmp_path_factory.mktemp("opencv")
    command = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
               "--no-deps", "--target", str(target), f"opencv-python-headless=={pin}"]  # fmt: skip
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired:
        pytest.skip(f"pip could not download opencv-python-headless=={pin} in 15 minutes")
    if done.returncode != 0:
        if any(message in done.stderr for message in _OFFLINE):
            pytest.skip(
                f"cannot download opencv-python-headless=={pin} (no package index reachable): "
                f"{done.stderr.strip().splitlines()[-1]}"
            )
        raise AssertionError(f"pip install opencv-python-headless=={pin} failed:\n{done.stderr}")
    return target, version


def _generate(out: Path, version: str, first_on_path: Path | None) -> str:
    env = dict(os.environ)
    if first_on_path is not None:
        env["PYTHONPATH"] = os.pathsep.join(
            [str(first_on_path), *filter(None, [env.get("PYTHONPATH")])]
        )
    root = Path(__file__).resolve().parent.parent
    done = subprocess.run([sys.executable, "-c", _GENERATE, version, str(out)], env=env,
                          cwd=root, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_the_smoke_dataset_is_the_same_under_another_opencv(tmp_path, other_opencv):
    import cv2

    folder, version = other_opencv
    mine = _generate(tmp_path / "mine", cv2.__version__, None)
    other = _generate(tmp_path / "other", version, folder)
    assert other.split()[0] == version and other.split()[1].startswith(str(folder)), other
    assert mine.split()[0] == cv2.__version__ != version

    a, b = _files(tmp_path / "mine" / "data"), _files(tmp_path / "other" / "data")
    assert a.keys() == b.keys() and len(a) == 8 * 81 + 1  # 8 conditions x 81 files, meta.json
    differing = sorted(name for name in a if a[name] != b[name])
    assert differing == [], f"{len(differing)} of {len(a)} files differ, e.g. {differing[:5]}"

    # And a run decodes them to the same arrays (cv2.imdecode, INTER_AREA to 32 px).
    with (
        np.load(tmp_path / "mine" / "decoded.npz") as x,
        np.load(tmp_path / "other" / "decoded.npz") as y,
    ):
        assert sorted(x.files) == sorted(y.files) and len(x.files) == 2 * 640
        unequal = [name for name in x.files if not np.array_equal(x[name], y[name])]
        assert unequal == [], f"{len(unequal)} decoded frames differ, e.g. {unequal[:5]}"
        assert x["sponge_0_75__29.jpg__32px"].shape == (32, 32, 3)
