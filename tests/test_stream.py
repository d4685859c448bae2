"""Streaming prediction (`bench.serving.stream`) and incremental inference (`bench.serving.incremental`)
on hand-made frames and small untrained networks: one row per frame from the first full
window on, the keep-newest policy under a slow model, stalls and short streams, and the
incremental path against the full-window forward."""

from __future__ import annotations

import csv
import time

import numpy as np
import pytest
import torch
import torch.nn as nn

from bench.data.normalize import ForceScaler, ImageStats
from bench.force_model import ForceModel
from bench.recipe.runtime import Runtime
from bench.registry import create_model
from bench.serving.incremental import IncrementalForce, incremental_parts
from bench.serving.stream import (
    COLUMNS,
    Source,
    StreamError,
    Take,
    WindowPredictor,
    classify,
    run_stream,
)

S = 8  # frame side of the hand-made frames


def _frames(n: int) -> list[np.ndarray]:
    """Frame i is filled with the value i (so a window's mean is easy to work out)."""
    return [np.full((S, S, 3), i, dtype=np.uint8) for i in range(n)]


def _last_frame_mean(clips: np.ndarray) -> np.ndarray:
    """A 'model' whose force is the mean of the clip's last frame: frame i gives i."""
    return clips[:, :, -1].reshape(len(clips), -1).mean(axis=1)


def _window_mean(clips: np.ndarray) -> np.ndarray:
    return clips.reshape(len(clips), -1).mean(axis=1)


def _read(path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _paced_source(images, fps, *, stall_after=None, stall_s=0.0):
    def frames():
        for i, image in enumerate(images):
            if stall_after is not None and i == stall_after:
                time.sleep(stall_s)
            yield image

    return Source(frames(), paced=True, name="--video test.mp4", realtime_fps=fps)


def test_an_unpaced_video_gives_every_frame_from_the_first_full_window_its_force(tmp_path):
    out = tmp_path / "stream.csv"
    source = Source(iter(_frames(10)), paced=False, name="--video v")
    report = run_stream(source, WindowPredictor(_window_mean, 4), out=out)
    rows = _read(out)
    assert list(rows[0]) == list(COLUMNS)
    # window 4: frames 3..9, each the mean of i-3..i = i - 1.5
    assert [int(r["frame"]) for r in rows] == list(range(3, 10))
    assert [float(r["force"]) for r in rows] == [i - 1.5 for i in range(3, 10)]
    assert {r["status"] for r in rows} == {"computed"}
    assert all(float(r["latency_ms"]) >= 0 for r in rows)
    summary = report.summary()
    assert summary["frames_read"] == 10 and summary["frames_computed"] == 7
    assert summary["frames_dropped"] == summary["frames_lost"] == 0


def test_every_k_computes_every_kth_frame_from_the_first_full_window(tmp_path):
    out = tmp_path / "every.csv"
    source = Source(iter(_frames(12)), paced=False, name="--video v")
    run_stream(source, WindowPredictor(_last_frame_mean, 3), out=out, every=3)
    rows = _read(out)
    assert [int(r["frame"]) for r in rows] == list(range(2, 12))
    computed = [int(r["frame"]) for r in rows if r["status"] == "computed"]
    assert computed == [2, 5, 8, 11]
    assert [float(r["force"]) for r in rows if r["status"] == "computed"] == [2, 5, 8, 11]
    skipped = [r for r in rows if r["status"] == "skipped"]
    assert len(skipped) == 6 and all(r["force"] == "" for r in skipped)


class _Slow:
    """A predictor taking `seconds` per force (the full window's mean of the last frame)."""

    def __init__(self, window: int, seconds: float) -> None:
        self.inner = WindowPredictor(_last_frame_mean, window)
        self.window = window
        self.seconds = seconds
        self.calls = 0

    def push(self, image):
        self.inner.push(image)

    @property
    def ready(self):
        return self.inner.ready

    def force(self):
        self.calls += 1
        time.sleep(self.seconds)
        return self.inner.force()


def test_a_slow_model_drops_frames_and_keeps_its_latency_bounded(tmp_path):
    # 100 fps for 1.2 s into a model that takes 50 ms a force: about one frame in five
    # can be computed. Keep-newest bounds each latency by ~two forces (100 ms), where a
    # model computing every frame would end 120 x 50 ms - 1.2 s = 4.8 s behind.
    out = tmp_path / "slow.csv"
    slow = _Slow(window=4, seconds=0.05)
    report = run_stream(_paced_source(_frames(120), 100.0), slow, out=out)
    rows = _read(out)
    assert [int(r["frame"]) for r in rows] == list(range(3, 120))  # each frame once, in order
    computed = [r for r in rows if r["status"] == "computed"]
    dropped = [r for r in rows if r["status"] == "dropped"]
    assert len(computed) == slow.calls and len(dropped) == 117 - len(computed)
    assert 10 <= len(computed) <= 30 and len(dropped) >= 80
    assert max(float(r["latency_ms"]) for r in computed) < 200.0
    # the computed force is the frame's own: its window ends at that frame
    assert all(float(r["force"]) == int(r["frame"]) for r in computed)
    assert report.summary()["frames_dropped"] == len(dropped)


def test_a_full_queue_loses_its_oldest_frame_and_marks_it(tmp_path):
    out = tmp_path / "lost.csv"
    slow = _Slow(window=2, seconds=0.08)
    run_stream(_paced_source(_frames(60), 200.0), slow, out=out, queue_size=3)
    rows = _read(out)
    statuses = [r["status"] for r in rows]
    assert "lost" in statuses and "dropped" in statuses
    assert [int(r["frame"]) for r in rows] == sorted(int(r["frame"]) for r in rows)
    computed = [r for r in rows if r["status"] == "computed"]
    assert max(float(r["latency_ms"]) for r in computed) < 300.0


def test_a_stalled_source_stops_with_a_complete_csv(tmp_path):
    out = tmp_path / "stall.csv"
    source = _paced_source(_frames(30), 200.0, stall_after=10, stall_s=1.5)
    with pytest.raises(StreamError, match=r"--video test.mp4: no frame for 0.3 s"):
        run_stream(source, WindowPredictor(_last_frame_mean, 4), out=out, stall_timeout=0.3)
    rows = _read(out)
    assert [int(r["frame"]) for r in rows] == list(range(3, 10))
    # Which frames before the stall are computed and which dropped depends on how the
    # threads are scheduled (keep-newest drops those that arrive while the model is busy).
    # The newest one before the stall is always computed: nothing newer arrives for 1.5 s.
    assert {r["status"] for r in rows} <= {"computed", "dropped"}
    assert rows[-1]["status"] == "computed"
    computed = [r for r in rows if r["status"] == "computed"]
    assert all(float(r["force"]) == int(r["frame"]) for r in computed)
    assert all(r["force"] == "" for r in rows if r["status"] == "dropped")


def test_a_stream_that_ends_before_its_first_window_names_the_source(tmp_path):
    out = tmp_path / "short.csv"
    source = Source(iter(_frames(3)), paced=False, name="--video short.mp4")
    with pytest.raises(StreamError, match=r"--video short.mp4: ended after 3 frame\(s\).*8"):
        run_stream(source, WindowPredictor(_last_frame_mean, 8), out=out)
    assert out.read_text().strip() == ",".join(COLUMNS)


# --------------------------------------------------------------------------- incremental


def _force_model(network: nn.Module, window: int, size: int) -> ForceModel:
    """A ForceModel around an untrained network; force range 0..1 N, so newtons equal the
    network's normalised output."""
    model = ForceModel()
    model.window, model.image_size = window, size
    model.runtime = Runtime.create("cpu", "off", False)
    model.scaler = ForceScaler(0.0, 1.0)
    model.stats = ImageStats.from_dict({"mean": [120.0, 110.0, 100.0], "std": [60.0, 50.0, 40.0]})
    model.network = network.eval()
    return model


def _full_window_forces(model: ForceModel, frames: list[np.ndarray]) -> list[float]:
    forces = []
    for end in range(model.window, len(frames) + 1):
        clip = np.stack(frames[end - model.window : end]).transpose(3, 0, 1, 2)[None]
        forces.append(float(model.predict_newtons(np.ascontiguousarray(clip))[0]))
    return forces


@pytest.mark.parametrize(
    ("name", "context"), [("resnet50_lstm", 6), ("vgg19_lstm", 6), ("resnet50", 1), ("vgg19", 1)]
)
def test_incremental_forces_equal_the_full_window_forward(name, context):
    torch.manual_seed(0)
    window, size = 6, 32
    network = create_model(name, window=window, image_size=size, width=0.125)
    model = _force_model(network, window, size)
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(15)]
    parts = incremental_parts(model.network)
    assert parts is not None and parts.context == context
    stream = IncrementalForce(model, parts)
    forces = []
    for frame in frames:
        stream.push(frame)
        if stream.ready:
            forces.append(stream.force())
    expected = _full_window_forces(model, frames)
    assert len(forces) == len(expected) == 10
    np.testing.assert_allclose(forces, expected, rtol=0, atol=1e-5)
    assert len(set(np.round(expected, 6))) > 1  # the forces differ from frame to frame
    # each frame encoded once: all 15 for the LSTM models, one per force for last-frame ones
    assert stream.encoded == (15 if context == window else 10)


def test_a_network_without_a_frame_split_runs_its_full_window():
    network = create_model("tdl_simplified", window=16, image_size=32, width=0.125)
    assert incremental_parts(network) is None


class _MeanHead(nn.Module):
    """A plug-in that opts in: forward = sigmoid(mean over the last 3 frames' features)."""

    stream_context = 3

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Conv2d(3, 4, 3), nn.AdaptiveAvgPool2d(1), nn.Flatten())

    def stream_encode(self, frames):
        return self.encoder(frames)

    def stream_head(self, features):
        return torch.sigmoid(features[:, -3:].mean(dim=(1, 2)))

    def forward(self, clip):
        b, c, t, h, w = clip.shape
        features = self.encoder(clip.transpose(1, 2).reshape(b * t, c, h, w)).reshape(b, t, -1)
        return self.stream_head(features)


def test_a_plug_in_opts_in_through_the_protocol():
    torch.manual_seed(0)
    model = _force_model(_MeanHead(), 5, 16)
    parts = incremental_parts(model.network)
    assert parts.source == "protocol" and parts.context == 3
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for _ in range(9)]
    stream = IncrementalForce(model, parts)
    forces = []
    for frame in frames:
        stream.push(frame)
        if stream.ready:
            forces.append(stream.force())
    np.testing.assert_allclose(forces, _full_window_forces(model, frames), rtol=0, atol=1e-5)
    assert stream.encoded == 3 + 4  # the first force needs 3 frames, each next one only 1


def test_a_protocol_with_a_bad_context_is_refused():
    bad = _MeanHead()
    bad.stream_context = 0
    with pytest.raises(ValueError, match="stream_context: expected a positive int"):
        incremental_parts(bad)


def test_classify_gives_rows_from_the_first_full_window_and_computes_the_newest_due_frame():
    # A window of 3 fills at frame 2; every frame is due, only the newest one (4) computed.
    assert classify([0, 1, 2, 3, 4], [], window=3, pushed=0, first_full=None, every=1) == Take(
        rows=((2, "dropped"), (3, "dropped"), (4, "computed")), target=4, first_full=2
    )
    # Later, every second frame from frame 2 on is due (6, 8); 5 never reached the window.
    assert classify([6, 7, 8], [5], window=3, pushed=3, first_full=2, every=2) == Take(
        rows=((5, "lost"), (6, "dropped"), (7, "skipped"), (8, "computed")),
        target=8,
        first_full=2,
    )
    # Nothing has a row before the window is full, a frame lost by then neither.
    assert classify([1], [0], window=3, pushed=0, first_full=None, every=1) == Take((), None, None)
    # A take of skipped frames alone computes nothing.
    assert classify([3], [], window=3, pushed=3, first_full=2, every=2) == Take(
        ((3, "skipped"),), None, 2
    )
