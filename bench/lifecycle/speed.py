"""Inference speed measured alone, once per architecture and host.

Inference time depends on the architecture, the input size, the precision, the threads and
the host, never on the trained weights. Runs trained side by side would time each other's
contention, so `bench table` trains without timing and then, with nothing of the table
running, measures each distinct timing configuration once (`bench.recipe.timing.measure`, a model
built with seed 0) and logs the figures to every FINISHED run that shares it: all seeds of
a row, and rows that differ only in training settings. A plain `bench run` times itself
after training, as before, and records the same tags.

Each timed run is tagged with the host CPU, the load average before and after the
measurement and its timing key (`bench.timing_key`); a table marks a timing taken while the
load average was above one per core (`is_loaded`).
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections.abc import Iterable

from bench.lifecycle.host import cpu_model, load_average, resolve_device_type

#: The metrics the timing step writes.
TIMING_METRICS = ("infer_ms_per_sample_b1", "infer_ms_per_sample_b32")
TIMING_BATCH_SIZES = (1, 32)


def timing_key(config) -> str:
    """What an inference time depends on, hashed: model and its arguments, input size,
    precision, memory format, threads, CPU kernels, device, repeats, batch sizes, the host
    CPU and torch."""
    import torch

    from bench.recipe.kernels import hash_value

    payload = {
        "model": config.model, "model_args": config.model_args, "window": config.window,
        "image_size": config.image_size, "width": config.width, "amp": config.amp,
        "channels_last": config.channels_last, "threads": config.threads,
        "device": resolve_device_type(config.device), "repeats": config.timing_repeats,
        "batch_sizes": TIMING_BATCH_SIZES, "cpu": cpu_model(), "torch": torch.__version__,
        "cpu_isa": hash_value(config.cpu_isa),
    }  # fmt: skip
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def is_loaded(tags: dict) -> bool:
    """Whether a run's timing was taken with a load average above one per core."""
    cores = float(tags.get("bench.timing_cores") or os.cpu_count() or 1)
    loads = [tags.get("bench.timing_load_before"), tags.get("bench.timing_load_after")]
    return any(v is not None and float(v) > cores for v in loads)


#: `model_size` figures already counted in this process, by (factory, model arguments).
_SIZES: dict[tuple, dict] = {}


def model_size(config) -> dict:
    """`bench.recipe.timing.model_summary` of the run's model at its size (params and GFLOPs per
    clip, counted on the meta device), counted once per process: the seeds and rows of a
    table share their models, and a count takes about 0.2 s at the smoke size. Keyed by the
    registered factory itself, so a name registered anew (a model file loaded again) is
    counted again."""
    from bench.recipe.timing import model_summary
    from bench.registry import get_entry

    kwargs = config.model_kwargs()
    key = (get_entry(config.model).factory, json.dumps(kwargs, sort_keys=True, default=repr))
    if key not in _SIZES:
        _SIZES[key] = model_summary(config.model, **kwargs)
    return dict(_SIZES[key])


def measure_alone(config, runtime=None, model=None) -> tuple[dict[str, float], dict[str, str]]:
    """`bench.recipe.timing.measure` of `config` under its runtime, and the tags that say where and
    under what load it was taken."""
    from bench.recipe.runtime import Runtime
    from bench.recipe.timing import measure

    if runtime is None:
        runtime = Runtime.create(config.device, config.amp, config.channels_last, config.threads)
    before = load_average()
    figures = measure(config.model, config.model_kwargs(), runtime,
                      batch_sizes=TIMING_BATCH_SIZES, repeats=config.timing_repeats,
                      model=model)  # fmt: skip
    after = load_average()
    tags = {
        "bench.timing_key": timing_key(config),
        "bench.timing_host": socket.gethostname(),
        "bench.timing_cpu": cpu_model(),
        "bench.timing_cores": str(os.cpu_count() or 1),
        "bench.timing_load_before": f"{before:.2f}",
        "bench.timing_load_after": f"{after:.2f}",
        "bench.timing_date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    return figures, tags


def has_timing(run) -> bool:
    """Whether `run` holds every timing metric."""
    return all(m in run.data.metrics for m in TIMING_METRICS)


def time_runs(configs: Iterable, *, experiment: str | None = None, say=print) -> int:
    """Time every configuration in `configs` whose FINISHED run has no inference time yet,
    one timing configuration at a time, and log the figures to each such run. A timing
    already taken on this host for the same timing key is reused. A run that has its timing
    is never timed again, wherever it was taken: an imported run (whose export leaves out
    the timing host) keeps the figures it came with. Returns how many measurements were
    taken."""
    import mlflow

    from bench.lifecycle.identity import find_run

    client = mlflow.MlflowClient()
    groups: dict[str, list] = {}
    seen: set[str] = set()
    for config in configs:
        run = find_run(config, experiment=experiment)
        if run is None or run.info.run_id in seen:
            continue
        seen.add(run.info.run_id)
        groups.setdefault(timing_key(config), []).append((config, run))
    taken = 0
    for key, members in groups.items():
        host = socket.gethostname()
        timed = [r for _, r in members if r.data.tags.get("bench.timing_host") == host
                 and has_timing(r) and r.data.tags.get("bench.timing_key") == key]  # fmt: skip
        untimed = [r for _, r in members if not has_timing(r)]
        if not untimed:
            continue
        if timed:
            source = timed[0]
            figures = {m: source.data.metrics[m] for m in TIMING_METRICS}
            tags = {k: v for k, v in source.data.tags.items() if k.startswith("bench.timing_")}
        else:
            config = members[0][0]
            say(f"timing {config.model} alone ({len(untimed)} run(s) share it)")
            figures, tags = measure_alone(config)
            figures = {m: figures[m] for m in TIMING_METRICS}
            taken += 1
        for run in untimed:
            run_id = run.info.run_id
            for name, value in figures.items():
                client.log_metric(run_id, name, value)
            for name, value in tags.items():
                client.set_tag(run_id, name, value)
    return taken


def time_alone(configs: list, experiment: str | None) -> None:
    """Inference times of the table's FINISHED runs that have none, each architecture
    measured once, alone, now that no job of the table runs (`bench.lifecycle.speed`)."""
    try:
        taken = time_runs(configs, experiment=experiment,
                          say=lambda line: print(line, flush=True))  # fmt: skip
    except Exception as err:  # a table without timings still renders; say why
        print(f"warning: inference timing failed ({type(err).__name__}: {err})", flush=True)
        return
    if taken:
        print(f"timed {taken} architecture(s) alone", flush=True)
