"""`bench perf train`: what a table costs to train here, measured and predicted.

For every distinct configuration of the chosen tables (rows x the profile's settings), one
process measures, alone and one model at a time, under the run's own `Runtime` (threads,
precision, memory format):

- the bare training step: `bench.recipe.train.train_one_epoch` (forward, MSE, backward and an Adam
  step, the clips standardised on the way) over uint8 batches as the loader hands them out,
  without augmentation (`train_step_seconds`);
- the recipe's step: the same with the run's augmentation, exactly as a run pays it
  (`recipe_step_seconds`), its timed calls alternating with the bare step's; bare / recipe
  is the share of a run's training time spent in the step itself (`step_share`, 1.0 when
  augmentation costs nothing on the step's critical path);
- one evaluation batch (`bench.recipe.train.predict`, no gradient, no augmentation).

A run's wall time is then predicted from its split (steps per epoch, validation and test
batches), the expected epochs (the budget, or `--expected-epochs`) and a fixed per-run
overhead; a table's wall time from its runs x seeds spread over `--jobs` parallel
one-per-core processes (longest first, as `bench table` submits them), each slowed by the
side-by-side factor. Timings depend on the host: every figure names the CPU, the threads,
the date and the load average around the measurement (docs/architecture.md, "Profiles").
"""

from __future__ import annotations

import heapq
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from bench.lifecycle.host import cpu_model
from bench.recipe.kernels import in_force, verify

#: A run's cost outside its epochs: start-up, data preparation, the frame cache check, MLflow
#: logging and the logged model (seconds; measured on smoke and quick runs here).
RUN_OVERHEAD_S = 20.0
#: One one-thread process beside another on a 2-core machine runs this much slower than alone
#: (measured here: 5-20% for the models of Table 1; the middle of that range).
SIDE_BY_SIDE_FACTOR = 1.12


@dataclass(frozen=True)
class StepCost:
    """Measured seconds of one configuration's training and evaluation batches."""

    label: str
    model: str
    train_step_seconds: float
    recipe_step_seconds: float
    eval_batch_seconds: float
    batch_size: int
    #: The augmentation of one batch alone (the frames the model reads): the only work the
    #: recipe's step adds to the bare one (NaN when not measured or the run has none).
    augment_seconds: float = float("nan")

    @property
    def step_share(self) -> float:
        return self.train_step_seconds / max(self.recipe_step_seconds, 1e-12)

    @property
    def serial_share(self) -> float:
        """bare / (bare + augmentation): the step share if the augmentation ran on the step's
        critical path, none of it beside the step (a floor of `step_share` that a 5 % gap
        between two timings of the whole step cannot resolve on a loaded machine)."""
        augment = 0.0 if math.isnan(self.augment_seconds) else self.augment_seconds
        return self.train_step_seconds / max(self.train_step_seconds + augment, 1e-12)

    @property
    def step_samples_per_s(self) -> float:
        return self.batch_size / max(self.train_step_seconds, 1e-12)

    @property
    def recipe_samples_per_s(self) -> float:
        return self.batch_size / max(self.recipe_step_seconds, 1e-12)


@dataclass(frozen=True)
class RunCost:
    """The predicted wall time of one run (one configuration at one seed)."""

    label: str
    step: StepCost
    train_batches: int
    eval_batches: int  # validation batches per epoch
    test_batches: int  # test fold and the Figure 4 trace
    epochs: int
    budget_tests: int = 0  # budgets tested on the way (a reference run's `budgets`)

    @property
    def epoch_seconds(self) -> float:
        return (self.train_batches * self.step.recipe_step_seconds
                + self.eval_batches * self.step.eval_batch_seconds)  # fmt: skip

    @property
    def seconds(self) -> float:
        tests = 1 + self.budget_tests  # the end's, and each budget's on the way
        return (self.epochs * self.epoch_seconds
                + tests * self.test_batches * self.step.eval_batch_seconds + RUN_OVERHEAD_S)  # fmt: skip


def makespan(durations: Sequence[float], jobs: int, factor: float = SIDE_BY_SIDE_FACTOR) -> float:
    """Wall time of `durations` run by `jobs` parallel workers, longest first, each taking
    the next job as soon as it is free (the order `bench table` submits in). With more than
    one worker every job runs `factor` times slower than alone."""
    if jobs < 1:
        raise ValueError(f"jobs: expected an integer >= 1, got {jobs!r}")
    slow = factor if jobs > 1 and len(durations) > 1 else 1.0
    free = [0.0] * jobs
    for duration in sorted(durations, reverse=True):
        heapq.heappush(free, heapq.heappop(free) + duration * slow)
    return max(free) if durations else 0.0


# --------------------------------------------------------------------------- measuring


def _uint8_batches(config, count: int, generator) -> list[dict]:
    """`count` batches shaped as the loader hands them out: uint8 clips (B, 3, T, H, W) in
    the loader's (B, T, H, W, 3) memory, targets in [0, 1]."""
    import torch

    shape = (config.batch_size, config.window, config.image_size, config.image_size, 3)
    batches = []
    for _ in range(count):
        clips = torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
        batches.append({"clip": clips.permute(0, 4, 1, 2, 3),
                        "target": torch.rand(config.batch_size, generator=generator),
                        "row": torch.arange(config.batch_size)})  # fmt: skip
    return batches


def measure_step(
    config, *, label: str | None = None, repeats: int = 3, warmup: int = 1, bare_only: bool = False
) -> StepCost:
    """Seconds per training step (bare and through the recipe) and per evaluation batch of
    `config` (a resolved `RunConfig`), on random data of its shape, under its runtime.
    `bare_only`: the bare step alone, on one batch (recipe and evaluation are NaN)."""
    import torch

    from bench.contract import frames_read
    from bench.data.augment import HybridAugment
    from bench.data.normalize import ImageStats, standardize
    from bench.recipe.runtime import Runtime
    from bench.recipe.timing import median_seconds
    from bench.recipe.train import build_model, build_optimizer, predict, train_one_epoch

    verify(config.cpu_isa)  # measured with the kernels its runs train with
    runtime = Runtime.create(config.device, config.amp, config.channels_last, config.threads)
    model = build_model(config, runtime)
    optimizer = build_optimizer(config, model)
    generator = torch.Generator().manual_seed(0)
    stats = ImageStats(mean=(0.45, 0.45, 0.45), std=(0.25, 0.25, 0.25))
    batches = _uint8_batches(config, 1 if bare_only else max(repeats, 2), generator)
    augment = HybridAugment(config.rotation_deg, config.shift) if config.augment else None

    # Both steps are the recipe's own (`train_one_epoch`): the bare one without the
    # augmentation, the recipe's with the run's.
    def step(augmentation) -> None:
        train_one_epoch(model, batches, optimizer, runtime, stats, augmentation,
                        torch.Generator().manual_seed(1), progress=False)  # fmt: skip

    def evaluate() -> None:
        predict(model, batches, runtime, stats, progress=False)

    per = len(batches)
    if bare_only:
        train_s = median_seconds([lambda: step(None)], runtime, repeats, warmup)[0] / per
        return StepCost(label or config.model, config.model, train_s, float("nan"),
                        float("nan"), config.batch_size)  # fmt: skip
    train_s, recipe_s = (seconds / per for seconds in median_seconds(
        [lambda: step(None), lambda: step(augment)], runtime, repeats, warmup))  # fmt: skip
    eval_s = median_seconds([evaluate], runtime, repeats, warmup)[0] / per
    augment_s = float("nan")
    if augment is not None:  # the frames read, standardised as the recipe hands them over
        frames = frames_read(model, config.window)
        uint8 = batches[0]["clip"] if frames is None else batches[0]["clip"][:, :, frames]
        clips = standardize(uint8.to(runtime.device), stats)
        warp = torch.Generator(device=clips.device).manual_seed(2)
        augment_s = median_seconds([lambda: augment(clips, warp)], runtime,
                                        max(10, repeats), warmup)[0]  # fmt: skip
    return StepCost(label or config.model, config.model, train_s, recipe_s, eval_s,
                    config.batch_size, augment_s)  # fmt: skip


# --------------------------------------------------------------------------- predicting


@dataclass
class TablePlan:
    """The distinct configurations of some tables, with their measured and predicted costs."""

    profile: str
    tables: list[str]
    seeds: int
    jobs: int
    runs: dict[str, RunCost] = field(default_factory=dict)  # config label -> one seed's cost
    members: dict[str, list[str]] = field(default_factory=dict)  # table -> config labels
    configs: dict[str, object] = field(default_factory=dict)  # config label -> RunConfig

    def table_seconds(self, table: str) -> tuple[float, float]:
        """(one-core seconds, wall seconds with `jobs` workers) of `table`'s runs x seeds."""
        durations = [self.runs[key].seconds for key in self.members[table]] * self.seeds
        return sum(durations), makespan(durations, self.jobs)

    def all_seconds(self) -> tuple[float, float]:
        durations = [run.seconds for run in self.runs.values()] * self.seeds
        return sum(durations), makespan(durations, self.jobs)


def _split_sizes(config) -> tuple[int, int, int]:
    from bench.recipe.prepare import prepare_data

    data = prepare_data(config, progress=False)
    return len(data.split.train), len(data.split.val), len(data.split.test)


def plan_tables(
    tables: Sequence[str],
    *,
    profile: str,
    seeds: int,
    jobs: int,
    sets: dict | None = None,
    data: str | None = None,
    models: Sequence[str] | None = None,
    expected_epochs: int | None = None,
    repeats: int = 3,
    say=print,
    reference: bool = False,
    doublings: int = 0,
) -> TablePlan:
    """Measure every distinct configuration of `tables` (one seed; seeds cost the same) and
    predict each run's wall time; with `reference`, of each row's reference run (its longer
    budget, and the test at each budget on the way: `bench.tables.reference`), trained to
    twice its budget `doublings` times (the run a failed certificate asks for)."""
    from bench.lifecycle.harness import resolve_config
    from bench.tables.declarations import TABLES
    from bench.tables.reference import as_reference
    from bench.tables.runbook import RunBook

    if doublings and not reference:
        raise ValueError("--doublings: a reference run's; give --reference with it")

    book = RunBook(profile=profile, data=data, split="random", experiment=None, progress=False)
    plan = TablePlan(profile, list(tables), seeds, jobs)
    steps: dict[tuple, StepCost] = {}
    sizes: dict[tuple, tuple[int, int, int]] = {}
    for number in tables:
        plan.members[number] = []
        for row in TABLES[number].rows:
            if models and row.model not in models:
                continue
            arguments = book.arguments(row, 0)
            arguments["sets"] = {**(sets or {}), **arguments["sets"]}
            config = resolve_config(**arguments)
            config = as_reference(config, doublings) if reference else config
            plan.configs.setdefault(_label(config), config)
            label = _label(config)
            if label not in plan.runs:
                plan.runs[label] = _run_cost(config, label, steps, sizes, expected_epochs,
                                             repeats, say)  # fmt: skip
            if label not in plan.members[number]:
                plan.members[number].append(label)
    return plan


def _run_cost(config, label: str, steps: dict, sizes: dict, expected_epochs: int | None,
              repeats: int, say) -> RunCost:  # fmt: skip
    """`config`'s predicted run: its step measured once per shape (`steps`), its folds'
    sizes once per split (`sizes`), over its epochs and each budget tested on the way."""
    shape = (config.model, tuple(sorted(config.model_args.items())), config.window,
             config.augment)  # fmt: skip
    if shape not in steps:
        say(f"measuring {label} ...")
        steps[shape] = measure_step(config, label=label, repeats=repeats)
    where = (config.split, config.target_stride, config.train_fraction, config.seed)
    if where not in sizes:
        sizes[where] = _split_sizes(config)
    n_train, n_val, n_test = sizes[where]
    batch = config.batch_size
    epochs = min(expected_epochs or config.epochs, config.epochs)
    return RunCost(label, steps[shape], math.ceil(n_train / batch), math.ceil(n_val / batch),
                   math.ceil(n_test / batch) + math.ceil(100 / batch), epochs,
                   sum(b < epochs for b in config.budgets))  # fmt: skip


def _label(config) -> str:
    """A configuration in a few words: the model, its arguments, what differs in the data."""
    label = config.model + "".join(f" {k}={v}" for k, v in sorted(config.model_args.items()))
    label += f" window {config.window}" if config.window != 32 else ""
    label += "" if config.train_fraction == 1 else f" train {config.train_fraction:g}"
    return label + ("" if config.augment else " no augmentation")


# --------------------------------------------------------------------------- report


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f}"


def render(plan: TablePlan, *, settings: dict, load: tuple[float, float], observed: dict) -> str:
    """`cost.md`: the host, the measured steps, each run's prediction, each table's."""
    lines = _render_header(plan, settings, load)
    lines += _render_steps(plan)
    lines += _render_tables(plan)
    lines += _render_observed(plan, observed)
    return "\n".join([*lines, ""])


def _render_header(plan: TablePlan, settings: dict, load: tuple[float, float]) -> list[str]:
    import torch

    loaded = max(load) > (os.cpu_count() or 1)
    epochs = ("the budget (an upper bound: a stopping rule set by hand ends runs earlier)."
              if settings.get("expected_epochs") is None
              else f"{settings['expected_epochs']} expected per run.")  # fmt: skip
    if settings.get("reference"):
        epochs += (" **Each row's certified reference run** (`--reference`): the profile's last "
                   "reference budget, the test fold and trace again at each budget on the way.")  # fmt: skip
        if settings.get("doublings"):
            epochs += (f" Trained to twice that budget {settings['doublings']} time(s) "
                       "(`--doublings`: the run a failed certificate asks for).")  # fmt: skip
    return [
        f"# Training cost, {plan.profile} profile",
        "",
        f"Measured by `bench perf train --profile {plan.profile}` on {time.strftime('%Y-%m-%d')}: "
        f"host CPU {cpu_model()} ({os.cpu_count()} cores), torch {torch.__version__}, "
        f"threads per run {settings['threads']}, CPU kernels {in_force()} (cpu_isa "
        f"{settings.get('cpu_isa', '?')}), precision {settings['amp']}, "
        f"channels_last {settings['channels_last']}; load average {load[0]:.2f} before, "
        f"{load[1]:.2f} after the measurement"
        + (" (**above one per core: the figures are unreliable**)." if loaded else "."),
        "",
        f"Settings: image {settings['image_size']} px, width {settings['width']}, window "
        f"{settings['window']}, batch {settings['batch_size']}, target stride "
        f"{settings['target_stride']}, epoch budget {settings['epochs']}, patience "
        f"{settings['patience']} (min_delta {settings['min_delta']:g}), "
        f"{plan.seeds} seed(s), {plan.jobs} parallel job(s).",
        "",
        "Per run: epochs x (training batches x recipe step + validation batches x evaluation "
        f"batch) + test and trace batches + {RUN_OVERHEAD_S:.0f} s start-up and logging. Per "
        f"table: the runs x seeds on {plan.jobs} one-thread process(es), longest first, each "
        f"{SIDE_BY_SIDE_FACTOR:.2f}x slower beside another (measured 1.05-1.20x). Epochs: "
        + epochs,
        "",
    ]


def _render_steps(plan: TablePlan) -> list[str]:
    lines = ["## Measured steps (seconds, median of repeats after a warm-up, alone)", "",
             "The recipe step is `bench.recipe.train.train_one_epoch` on uint8 batches: loading, "
             "standardisation and augmentation included as a run pays them. Step share = bare "
             "/ recipe: the part of a run's training time spent in the step itself; the two "
             "steps' timed calls alternate (bare, recipe, then recipe, bare, ...), so that "
             "the machine's spells of load fall on both alike. Augmentation: one batch's "
             "warp alone (the frames the model reads), the only work the recipe adds to the "
             "bare step; bare / (bare + augmentation) is the step share if none of it ran "
             "beside the step, a floor that does not rest on the difference of two timings "
             "of the whole step.", "",
             "| configuration | train step (bare) | train step (recipe) | step share "
             "| augmentation | bare / (bare + augmentation) | eval batch "
             "| train batches / epoch | epochs | predicted run (min) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for run in sorted(plan.runs.values(), key=lambda r: -r.seconds):
        s = run.step
        augment = "—" if math.isnan(s.augment_seconds) else f"{s.augment_seconds:.4f}"
        lines.append(f"| {run.label} | {s.train_step_seconds:.3f} | {s.recipe_step_seconds:.3f} "
                     f"| {s.step_share:.2f} | {augment} | {s.serial_share:.3f} "
                     f"| {s.eval_batch_seconds:.3f} | {run.train_batches} "
                     f"| {run.epochs} | {_minutes(run.seconds)} |")  # fmt: skip
    return lines


def _render_tables(plan: TablePlan) -> list[str]:
    lines = ["", "## Predicted wall time per table", "",
             "| table | runs (configurations x seeds) | one-core minutes | wall minutes |",
             "|---|---|---|---|"]  # fmt: skip
    for number in plan.tables:
        core, wall = plan.table_seconds(number)
        count = len(plan.members[number]) * plan.seeds
        lines.append(f"| {number} | {count} | {_minutes(core)} | **{_minutes(wall)}** |")
    if len(plan.tables) > 1:
        core, wall = plan.all_seconds()
        lines.append(f"| all (shared runs once) | {len(plan.runs) * plan.seeds} | "
                     f"{_minutes(core)} | **{_minutes(wall)}** |")  # fmt: skip
    return lines


def _render_observed(plan: TablePlan, observed: dict) -> list[str]:
    if not observed:
        return []
    lines = ["", "## Training samples/s: real runs against the bare step", "",
             "| configuration | run (samples/s) | bare step (samples/s) | ratio | run id |",
             "|---|---|---|---|---|"]  # fmt: skip
    for label, (rate, run_id) in observed.items():
        bare = plan.runs[label].step.step_samples_per_s
        lines.append(f"| {label} | {rate:.1f} | {bare:.1f} | {rate / bare:.2f} | {run_id} |")
    return lines


def observed_rates(plan: TablePlan, configs: dict) -> dict[str, tuple[float, str]]:
    """For each configuration with a FINISHED run in the store: its `train_samples_per_s`."""
    from bench.lifecycle.identity import find_run

    found = {}
    for label, config in configs.items():
        try:
            run = find_run(config)
        except Exception:  # no store, or no such run: nothing observed
            continue
        if run is not None and "train_samples_per_s" in run.data.metrics:
            found[label] = (run.data.metrics["train_samples_per_s"], run.info.run_id)
    return found
