"""Writing the synthetic dataset: folders, labels, JPEGs by a process pool, and meta.json.

It writes exactly the real layout (docs/architecture.md "Data"): `[object]_[degree]_[code]/N.jpg`
and `test.txt` lines `N,force,dummy`, plus `meta.json` with every generator parameter, the
group boundaries and the noise floor. `ensure_synthetic` keeps one generated dataset per
profile and seed in the cache.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.data.labels import LABEL_FILE
from bench.data.synth.physics import ConditionTrack, simulate_condition
from bench.data.synth.render import GroupMotion, render_frames
from bench.data.synth.spec import CODE_BY_LUX, SYNTH_PROFILES, SynthSpec, validate_spec
from bench.recipe.paths import cache_root

GENERATOR_NAME = "visforce-bench synthetic"
# 3: the frames drawn, resized and remapped by numpy (`bench.data.synth.raster`), no longer by
# OpenCV, whose 4.x and 5.x gave other bytes; the labels and meta.json's noise floor as in 2.
GENERATOR_VERSION = "3"
META_FILE = "meta.json"

NOISE_FLOOR_FORMULA = (
    "MSE_floor = mean(sigma^2) / (fmax - fmin)^2, R2_floor = 1 - MSE_floor / Var(y), with "
    "sigma the load-cell noise (N) of each frame, fmin / fmax the min and max of all labels "
    "and y = (label - fmin) / (fmax - fmin) the min-max-normalised labels. A lower bound: the "
    "per-group zero offsets (see *_with_offsets) and per-group material variation are also "
    "invisible to a camera."
)


# --- the output folder and meta.json -----------------------------------------------------


def _read_meta(folder: Path) -> dict | None:
    try:
        meta = json.loads((folder / META_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("generator") == GENERATOR_NAME else None


def _meta_header(spec: SynthSpec, *, complete: bool) -> dict:
    """The first fields of meta.json: which generator wrote it, whether it finished, the spec."""
    return {
        "generator": GENERATOR_NAME,
        "generator_version": GENERATOR_VERSION,
        "complete": complete,
        "spec": spec.to_json(),
    }


def _prepare_output(out: Path, spec: SynthSpec) -> None:
    """Create `out`, or accept it if empty or a synthetic dataset of this very spec."""
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        meta = _read_meta(out)
        same = (
            meta is not None
            and meta.get("generator_version") == GENERATOR_VERSION
            and meta.get("spec") == spec.to_json()
        )
        if not same:
            raise FileExistsError(
                f"--out {out}: folder is not empty and is not a synthetic dataset of this "
                f"spec (profile {spec.profile!r}, seed {spec.seed}, generator "
                f"{GENERATOR_VERSION}); refusing to write into it: choose a new or empty folder"
            )
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / META_FILE, _meta_header(spec, complete=False))


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _write_labels(folder: Path, track: ConditionTrack) -> np.ndarray:
    """Write test.txt, lines `N,force,dummy` (6 significant digits); return the forces as written."""
    lines = [
        f"{n},{f:.6g},{d:.6g}"
        for n, f, d in zip(
            range(1, len(track.label) + 1), track.label.tolist(), track.dummy.tolist()
        )
    ]
    (folder / LABEL_FILE).write_text("\n".join(lines) + "\n")
    return np.array([float(line.split(",")[1]) for line in lines])


def noise_floor(labels: list[np.ndarray], sigmas: list[float], offsets: list[np.ndarray]) -> dict:
    """The best MSE / R2 any model can reach on min-max-normalised labels (NOISE_FLOOR_FORMULA).

    `labels` per condition; `sigmas` the load-cell noise of each condition; `offsets` the
    zero offset of each frame of each condition.
    """
    y_all = np.concatenate(labels)
    fmin, fmax = float(y_all.min()), float(y_all.max())
    span2 = (fmax - fmin) ** 2
    n = np.array([len(y) for y in labels], dtype=np.float64)
    mean_sigma2 = float(np.sum(n * np.square(sigmas)) / n.sum())
    var_y = float(np.var((y_all - fmin) / (fmax - fmin)))
    mse = mean_sigma2 / span2
    mse_offsets = (mean_sigma2 + float(np.mean(np.square(np.concatenate(offsets))))) / span2
    return {
        "mse": mse,
        "r2": 1.0 - mse / var_y,
        "mse_with_offsets": mse_offsets,
        "r2_with_offsets": 1.0 - mse_offsets / var_y,
        "load_cell_sigma": math.sqrt(mean_sigma2),
        "force_min": fmin,
        "force_max": fmax,
        "normalised_label_variance": var_y,
        "formula": NOISE_FLOOR_FORMULA,
    }


def _dataset_meta(
    spec: SynthSpec, tracks: list[ConditionTrack], written_labels: list[np.ndarray], n_frames: int
) -> dict:
    """meta.json of a finished dataset; `written_labels` are the forces as test.txt has them."""
    offsets = [
        np.concatenate([np.full(g["n_frames"], g["load_cell_offset"]) for g in t.groups])
        for t in tracks
    ]
    floor = noise_floor(written_labels, [spec.load_cell_sigma] * len(tracks), offsets)
    return {
        **_meta_header(spec, complete=True),
        "n_frames": n_frames,
        "force_unit": "N",
        "noise_floor": floor,
        "conditions": [
            _condition_meta(spec, t, written) for t, written in zip(tracks, written_labels)
        ],
    }


def _condition_meta(spec: SynthSpec, track: ConditionTrack, written_labels: np.ndarray) -> dict:
    return {
        "name": track.name,
        "object": track.object,
        "angle": track.angle,
        "lux": track.lux,
        "illumination_code": CODE_BY_LUX[track.lux],
        "n_frames": len(track.label),
        "load_cell_sigma": spec.load_cell_sigma,
        "force_min": float(written_labels.min()),
        "force_max": float(written_labels.max()),
        "groups": track.groups,
    }


# --- the frames, by a process pool over groups -------------------------------------------


@dataclass(frozen=True)
class GroupRenderJob:
    """A work item of the pool: render one group's frames and write them as JPEGs."""

    spec: SynthSpec
    condition_index: int  # in spec.conditions()
    group_index: int  # in the condition
    first_frame: int  # N of the group's first file N.jpg
    folder: str  # the condition's folder
    motion: GroupMotion

    @property
    def n_frames(self) -> int:
        return len(self.motion.tip)


def _render_jobs(
    spec: SynthSpec, index: int, track: ConditionTrack, folder: Path
) -> list[GroupRenderJob]:
    """One job per group of condition `index`, its motion cut out of the condition's track."""
    jobs = []
    for g in track.groups:
        lo, hi = g["first_frame"] - 1, g["last_frame"]
        motion = GroupMotion(
            tip=track.tip[lo:hi],
            surface=track.surface[lo:hi],
            surface_x=track.surface_x[lo:hi],
            fold=track.fold[lo:hi],
        )
        jobs.append(
            GroupRenderJob(
                spec=spec,
                condition_index=index,
                group_index=g["index"],
                first_frame=g["first_frame"],
                folder=str(folder),
                motion=motion,
            )
        )
    return jobs


def _write_group_jpegs(job: GroupRenderJob) -> int:
    """Worker: render and write the JPEGs of one group; returns the number of frames.

    OpenCV's JPEG encoder (libjpeg-turbo, baseline, 4:2:0, quality `jpeg_quality`) gives the
    same bytes for the same frame from opencv-python-headless 4.8 to 5.x (checked by
    tests/test_synth_versions.py); it is the only OpenCV the generator uses."""
    import cv2

    cv2.setNumThreads(1)
    params = [cv2.IMWRITE_JPEG_QUALITY, job.spec.jpeg_quality]
    frames = render_frames(job.spec, job.condition_index, job.group_index, job.motion)
    for offset, image in enumerate(frames):
        frame = job.first_frame + offset
        ok, data = cv2.imencode(".jpg", image, params)
        if not ok:
            raise RuntimeError(f"cv2.imencode failed for frame {frame} in {job.folder}")
        with open(os.path.join(job.folder, f"{frame}.jpg"), "wb") as fh:
            fh.write(data.tobytes())
    return job.n_frames


def _pool_context():
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def _render_all(
    jobs: list[GroupRenderJob], *, workers: int | None, desc: str, progress: bool
) -> None:
    """Run every job, in this process for small datasets, else in a pool of `workers`."""
    from tqdm import tqdm

    total = sum(job.n_frames for job in jobs)
    if workers is None:
        workers = 1 if total < 2000 else (os.cpu_count() or 1)
    workers = max(1, min(workers, len(jobs)))
    bar = tqdm(total=total, unit="frame", desc=desc, disable=not progress)
    try:
        if workers == 1:
            for job in jobs:
                bar.update(_write_group_jpegs(job))
        else:
            _render_in_pool(jobs, workers, bar)
    finally:
        bar.close()


def _render_in_pool(jobs: list[GroupRenderJob], workers: int, bar) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(workers, mp_context=_pool_context()) as pool:
        futures = [pool.submit(_write_group_jpegs, job) for job in jobs]
        try:
            for future in as_completed(futures):
                bar.update(future.result())
        except BaseException:
            for future in futures:
                future.cancel()
            raise


# --- the dataset ---------------------------------------------------------------------------


def generate(
    out: Path | str, spec: SynthSpec, *, progress: bool = True, workers: int | None = None
) -> dict:
    """Write the synthetic dataset of `spec` into `out`; return (and write) its meta.json.

    Refuses a non-empty `out` unless it holds a synthetic dataset of the same spec and
    generator version (user data is never overwritten). Physics runs here (it is cheap);
    the frames are rendered by a process pool over (condition, group).
    """
    validate_spec(spec)
    out = Path(out)
    _prepare_output(out, spec)

    tracks = [simulate_condition(spec, i) for i in range(len(spec.conditions()))]
    written_labels: list[np.ndarray] = []
    jobs: list[GroupRenderJob] = []
    for index, track in enumerate(tracks):
        folder = out / track.name
        folder.mkdir(exist_ok=True)
        written_labels.append(_write_labels(folder, track))
        jobs += _render_jobs(spec, index, track, folder)
    _render_all(jobs, workers=workers, desc=f"synth {spec.profile}", progress=progress)

    n_frames = sum(job.n_frames for job in jobs)
    meta = _dataset_meta(spec, tracks, written_labels, n_frames)
    _write_json(out / META_FILE, meta)
    return meta


def is_complete(folder: Path) -> bool:
    """Whether `folder` holds a finished synthetic dataset of this generator version."""
    meta = _read_meta(folder)
    return bool(
        meta and meta.get("complete") and meta.get("generator_version") == GENERATOR_VERSION
    )


def ensure_synthetic(
    profile: str = "quick", seed: int = 0, *, root: Path | None = None, progress: bool = True
) -> Path:
    """The synthetic dataset of `profile` and `seed`, generated on first use.

    It lives in `(root or cache_root()/"synthetic") / f"{profile}-seed{seed}-{GENERATOR_VERSION}"`;
    it is written to a hidden temporary sibling and renamed when complete, so an interrupted
    generation never looks like a dataset.
    """
    if profile not in SYNTH_PROFILES:
        raise ValueError(
            f"unknown synthetic profile {profile!r}; known: {', '.join(SYNTH_PROFILES)}"
        )
    spec = replace(SYNTH_PROFILES[profile], seed=seed)
    base = Path(root) if root is not None else cache_root() / "synthetic"
    final = base / f"{profile}-seed{seed}-{GENERATOR_VERSION}"
    if is_complete(final):
        return final
    if final.exists():
        raise FileExistsError(
            f"{final} exists but is not a complete synthetic dataset; remove it to regenerate"
        )
    base.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=base))
    try:
        generate(tmp, spec, progress=progress)
        try:
            os.rename(tmp, final)
        except OSError:
            if not is_complete(final):  # not a concurrent generation that finished first
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
