"""Per-frame latency of every model on this CPU, engine by engine: can it run live?
(`bench perf latency`, `bench.commands.perf`)

    bench perf latency                      # every model, quick and paper size
    bench perf latency --models tdl_simplified resnet50_lstm --sizes paper
    bench perf latency --out results/latency.md

For each model at the quick profile's size (32 px, width 0.125) and at the paper's (112 px,
width 1.0), window 32, batch 1, each engine is timed in one process, one after another with
nothing else running, on 1 and on 2 threads:

- eager fp32: the run's `ForceModel` path (uint8 clip -> standardise -> network in
  channels_last -> newtons), as `bench predict --stream` runs it;
- eager bf16: the same under bf16 autocast, only where the CPU has native bf16 (AVX512-BF16
  or AMX; elsewhere bf16 is emulated and slower, `results/quick/precision.md`);
- onnxruntime: the model exported by `bench.serving.export` (the same preprocessing in the graph),
  on ONNX Runtime's CPU provider with every graph optimisation (BatchNorm folded into the
  convolutions among them);
- incremental: where the model encodes each frame on its own (`bench.serving.incremental`), one new
  frame encoded and the temporal head run per force, eager fp32.

Each cell: 3 warm-up calls (1 for a call over half a second), then calls until `--budget-s`
seconds or 200 calls (at least `--min-calls`, 3 for a call over a second), each a new
frame's force; p50 and p99 in ms per frame. "Sustains" is the
highest camera rate at which 99 % of frames are done before the next one arrives,
1000 / p99, with every frame computed. The weights are untrained (seeded): the time of a
forward pass does not depend on them. The FLOPs per clip (`bench.recipe.timing.count_gflops`)
against the machine's measured fp32 GFLOP/s (a 2048 x 2048 matmul) give the lowest time any
engine could reach.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.data.normalize import ForceScaler, ImageStats
from bench.force_model import ForceModel
from bench.lifecycle.host import cpu_model
from bench.recipe.runtime import Runtime
from bench.recipe.timing import count_gflops, model_summary, timed_seconds
from bench.registry import create_model, list_models
from bench.serving.engines import OnnxForceModel
from bench.serving.export import export_model
from bench.serving.incremental import IncrementalForce, incremental_parts

SIZES = {"quick": (32, 0.125), "paper": (112, 1.0)}
WINDOW = 32
CAMERA_FPS = 120.0  # the real dataset's camera


def native_bf16() -> bool:
    """AVX512-BF16 or AMX-BF16 in the CPU flags: bf16 arithmetic in hardware."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def measured_gflops(threads: int) -> float:
    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(2):
        a @ b
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < 1.0:
        a @ b
        calls += 1
    return 2 * 2048**3 * calls / (time.perf_counter() - start) / 1e9


def force_model(name: str, size: int, width: float, amp: str) -> ForceModel:
    torch.manual_seed(0)
    model = ForceModel()
    model.window, model.image_size = WINDOW, size
    model.runtime = Runtime.create("cpu", amp, True)
    model.scaler = ForceScaler(0.0, 10.0)
    model.stats = ImageStats.from_dict({"mean": [120.0] * 3, "std": [60.0] * 3})
    network = create_model(name, window=WINDOW, image_size=size, width=width)
    model.network = model.runtime.model(network).eval()
    return model


def time_calls(step, budget_s: float, min_calls: int) -> np.ndarray:
    """Milliseconds of each timed call (`bench.recipe.timing.timed_seconds`): after warm-up
    (the first call, and 2 more when it took under half a second), until `budget_s` or 200
    calls, at least `min_calls` (3 for calls over a second: the p99 of a slow model is then
    its slowest call)."""
    cpu = Runtime(torch.device("cpu"))
    (first,) = timed_seconds([step], cpu, repeats=1, warmup=0)[0]
    if first > 1.0:
        min_calls = min(min_calls, 3)
    (times,) = timed_seconds([step], cpu, repeats=min_calls, warmup=2 if first < 0.5 else 0,
                             budget_s=budget_s, max_repeats=max(200, min_calls))  # fmt: skip
    return np.array(times) * 1e3


def frames_stream(size: int):
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 256, (64, size, size, 3), dtype=np.uint8)
    i = 0

    def next_frame():
        nonlocal i
        i += 1
        return pool[i % len(pool)]

    return next_frame


def window_step(predict, size: int):
    """A full-window force per call: a ring of WINDOW frames, one new frame each call."""
    next_frame = frames_stream(size)
    ring = [next_frame() for _ in range(WINDOW)]

    def step():
        ring.append(next_frame())
        del ring[0]
        clip = np.ascontiguousarray(np.stack(ring).transpose(3, 0, 1, 2)[None])
        predict(clip)

    return step


def incremental_step(model: ForceModel, parts, size: int):
    next_frame = frames_stream(size)
    stream = IncrementalForce(model, parts)
    while not stream.ready:
        stream.push(next_frame())
    stream.force()

    def step():
        stream.push(next_frame())
        stream.force()

    return step


def measure_model(name, size_name, threads_list, budget_s, min_calls, bf16, tmp):
    size, width = SIZES[size_name]
    rows = []
    fp32 = force_model(name, size, width, "off")
    gflops = count_gflops(fp32.network.float(), (1, 3, WINDOW, size, size))
    engines = [("eager fp32", lambda: window_step(fp32.predict_newtons, size))]
    if bf16:
        model16 = force_model(name, size, width, "bf16")
        engines.append(("eager bf16", lambda: window_step(model16.predict_newtons, size)))
    onnx_path = Path(tmp) / f"{name}-{size_name}.onnx"
    started = time.perf_counter()
    export_model(fp32, "onnx", onnx_path)
    export_s = time.perf_counter() - started
    parts = incremental_parts(fp32.network)
    for threads in threads_list:
        torch.set_num_threads(threads)
        cells = list(engines)
        session = OnnxForceModel(onnx_path, threads=threads)
        cells.append(("onnxruntime", lambda s=session: window_step(s.predict, size)))
        if parts is not None:
            cells.append(("incremental", lambda: incremental_step(fp32, parts, size)))
        for engine, make in cells:
            ms = time_calls(make(), budget_s, min_calls)
            p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
            rows.append({
                "model": name, "size": size_name, "engine": engine, "threads": threads,
                "p50_ms": p50, "p99_ms": p99, "calls": len(ms), "sustains_fps": 1e3 / p99,
                "gflops": gflops, "export_s": export_s,
                # one force's FLOPs: the clip; incremental, a CNN+LSTM encodes one frame of
                # its window per force (the LSTM head is left out), a last-frame CNN's clip
                # is already one frame
                "force_gflops": gflops / WINDOW
                if engine == "incremental" and parts.context > 1 else gflops,
            })  # fmt: skip
            print(f"{name:20s} {size_name:5s} {engine:12s} {threads}t  p50 {p50:8.2f} ms  "
                  f"p99 {p99:8.2f} ms  ({len(ms)} calls)", flush=True)  # fmt: skip
        del session
    return rows


def render(rows, args, machine, wall_min, untimed=()) -> str:
    """The Markdown report: the setup, a table per size, the best engine per model, the
    verdict on the camera's rate and the models left untimed."""
    import torch as _torch

    try:
        import onnxruntime

        ort_version = onnxruntime.__version__
    except ImportError:  # pragma: no cover - a dependency of the project
        ort_version = "?"
    command = " ".join(["bench", *args.argv])
    lines = [
        "# Per-frame latency: which model runs live on this CPU",
        "",
        f"- Machine: {machine['cpu']}, {os.cpu_count()} cores; native bf16: "
        f"{'yes' if machine['bf16'] else 'no (eager bf16 not timed: emulated, slower)'}.",
        f"- Measured fp32 matmul (2048 x 2048): {machine['gflops'][1]:.1f} GFLOP/s on 1 thread, "
        f"{machine['gflops'][2]:.1f} on 2.",
        f"- torch {_torch.__version__}, onnxruntime {ort_version}; batch 1, window {WINDOW}, "
        "untrained (seeded) weights; each cell timed alone in one process.",
        f"- Made by: `{command}`.",
        f"- Wall time: {wall_min:.1f} min.",
        "",
        "p50 / p99 are milliseconds per frame (one new frame's force); *sustains* is 1000 / "
        "p99: the highest camera rate at which 99 % of frames are done before the next one, "
        "every frame computed. *floor* is the FLOPs per clip over the measured matmul rate, "
        "the least time a full-window engine could take on these cores. The real dataset's "
        f"camera runs at {CAMERA_FPS:.0f} fps: p99 under {1e3 / CAMERA_FPS:.2f} ms.",
        "",
    ]
    lines += _size_tables(rows, machine)
    best = {}
    for r in rows:
        key = (r["model"], r["size"])
        if key not in best or r["p99_ms"] < best[key]["p99_ms"]:
            best[key] = r
    lines += ["## Best engine per model", "",
              "| model | size | best engine | threads | p99 ms | sustains fps | 120 fps? |",
              "|---|---|---|---:|---:|---:|---|"]  # fmt: skip
    for (name, size_name), r in best.items():
        ok = "yes" if r["p99_ms"] < 1e3 / CAMERA_FPS else "no"
        lines.append(f"| {name} | {size_name} | {r['engine']} | {r['threads']} | "
                     f"{r['p99_ms']:.2f} | {r['sustains_fps']:.1f} | {ok} |")  # fmt: skip
    lines.append("")
    lines += verdict(best, machine)
    lines += _untimed_section(untimed, machine)
    return "\n".join(lines)


def _size_tables(rows, machine) -> list[str]:
    """One table per size: every model and engine, p50 and p99 on 1 and 2 threads."""
    lines: list[str] = []
    for size_name in [s for s in SIZES if any(r["size"] == s for r in rows)]:
        size, width = SIZES[size_name]
        lines += [f"## {size_name} size ({size} px, width {width})", ""]
        lines.append("| model | GFLOPs / clip | engine | p50 ms (1 t) | p99 ms (1 t) | "
                     "p50 ms (2 t) | p99 ms (2 t) | sustains fps (2 t) | floor ms (2 t) |")  # fmt: skip
        lines.append("|---|---:|---|---:|---:|---:|---:|---:|---:|")
        subset = [r for r in rows if r["size"] == size_name]
        for name in dict.fromkeys(r["model"] for r in subset):
            for engine in dict.fromkeys(r["engine"] for r in subset if r["model"] == name):
                by = {r["threads"]: r for r in subset if r["model"] == name
                      and r["engine"] == engine}  # fmt: skip
                one, two = by.get(1), by.get(2)
                gflops = (one or two)["gflops"]
                floor = gflops / machine["gflops"][2] * 1e3 if engine != "incremental" else None

                def cell(r, key):
                    return f"{r[key]:.2f}" if r else "-"

                sustains = f"{two['sustains_fps']:.1f}" if two else "-"
                shown_floor = f"{floor:.2f}" if floor is not None else "-"
                lines.append(
                    f"| {name} | {gflops:.3f} | {engine} | {cell(one, 'p50_ms')} | "
                    f"{cell(one, 'p99_ms')} | {cell(two, 'p50_ms')} | {cell(two, 'p99_ms')} | "
                    f"{sustains} | {shown_floor} |"
                )
        lines.append("")
    return lines


def _untimed_section(untimed, machine) -> list[str]:
    """The models left untimed, with the FLOP floor that rules the camera's rate out."""
    lines: list[str] = []
    if untimed:
        budget_s = 1 / CAMERA_FPS
        peak = max(machine["gflops"].values())
        lines += ["## Not timed (`--untimed-over`): the FLOPs alone rule the camera's rate out",
                  "", "| model | size | GFLOPs / clip | floor ms (2 t) | GFLOP/s for "
                  f"{CAMERA_FPS:.0f} fps |", "|---|---|---:|---:|---:|"]  # fmt: skip
        for name, size_name, gflops in untimed:
            lines.append(f"| {name} | {size_name} | {gflops:.1f} | "
                         f"{gflops / machine['gflops'][2] * 1e3:.0f} | "
                         f"{gflops / budget_s:,.0f} (measured peak {peak:.0f}) |")  # fmt: skip
        lines.append("")
    return lines


def verdict(best: dict, machine: dict) -> list[str]:
    """What stands between each model's best engine and the camera's rate, in numbers:
    the FLOPs of one force against what the cores compute per second."""
    budget_ms = 1e3 / CAMERA_FPS
    peak = max(machine["gflops"].values())
    lines = [f"## Can {CAMERA_FPS:.0f} fps be reached here?", ""]
    reached = [f"{n} ({s})" for (n, s), r in best.items() if r["p99_ms"] < budget_ms]
    lines.append(f"Reached (p99 under {budget_ms:.2f} ms, best engine): "
                 f"{', '.join(reached) if reached else 'none'}.")  # fmt: skip
    lines.append("")
    for (name, size_name), r in best.items():
        if r["p99_ms"] < budget_ms:
            continue
        # the FLOPs one force costs: the whole clip, or one frame's encoding for incremental
        per_force = r["force_gflops"]
        needed = per_force / (budget_ms / 1e3)
        lines.append(
            f"- {name} ({size_name}): best {r['engine']} on {r['threads']} thread(s), p99 "
            f"{r['p99_ms']:.2f} ms = {r['sustains_fps']:.0f} fps. One force costs "
            f"{per_force:.3g} GFLOP"
            f"; {budget_ms:.2f} ms per force needs {needed:.0f} GFLOP/s, against "
            f"{peak:.0f} measured (matmul) here: "
            + ("out of reach of these cores at any efficiency." if needed > peak else
               f"within the cores' peak, so the gap ({r['p99_ms'] / budget_ms:.1f}x) is "
               "overhead and efficiency, not arithmetic.")
        )  # fmt: skip
    lines.append("")
    return lines


def measure_all(args: argparse.Namespace) -> str:
    """Every model of `args.models` (default: every registered one) at each of `args.sizes`
    on each of `args.threads`, engine by engine, and the Markdown report of it (written to
    `args.out` when given)."""
    models = args.models or [m for m in list_models() if not m.startswith("_")]
    started = time.perf_counter()
    machine = {
        "cpu": cpu_model(),
        "bf16": native_bf16(),
        "gflops": {t: measured_gflops(t) for t in (1, 2)},
    }
    print(f"{machine['cpu']}: {machine['gflops'][1]:.1f} GFLOP/s on 1 thread, "
          f"{machine['gflops'][2]:.1f} on 2; native bf16: {machine['bf16']}")  # fmt: skip
    rows, untimed = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for size_name in args.sizes:
            for name in models:
                size, width = SIZES[size_name]
                gflops = model_summary(name, window=WINDOW, image_size=size, width=width)["gflops"]
                if args.untimed_over is not None and gflops > args.untimed_over:
                    untimed.append((name, size_name, gflops))
                    print(f"{name:20s} {size_name:5s} untimed: {gflops:.1f} GFLOPs per clip")
                    continue
                rows += measure_model(name, size_name, args.threads, args.budget_s,
                                      args.min_calls, machine["bf16"], tmp)  # fmt: skip
    report = render(rows, args, machine, (time.perf_counter() - started) / 60, untimed)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(report)
    return report
