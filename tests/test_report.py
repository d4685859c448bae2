"""`bench report` (bench.report): the comparison of two rows (a Student-t interval over units,
the paired cluster bootstrap, P(A>B)) on cases worked out by hand, the comparisons and
sentences, and the page built from tiny in-memory tables and runs.

Nothing here trains or opens a tracking store: the runs come from an in-memory `Source`.
The page in a real browser is tests/e2e/test_report.py.
"""

from __future__ import annotations

import itertools
import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.report import build_report
from bench.report.bootstrap import (
    align,
    compare_rows,
    paired_difference,
    probability_of_improvement,
    r2_rows,
    t_interval,
    two_level,
)
from bench.report.compare import mean_interval, pairs, sentences
from bench.report.page import pairs_table
from bench.report.runs import ReportTable, StoredRun, read_tables, table_files

# --------------------------------------------------------------------------- the comparison


def test_r2_rows_is_r2_and_nan_without_variance():
    y = np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]])
    p = np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    assert r2_rows(y, p)[0] == pytest.approx(1 - 1 / 2)  # ss_res 1, ss_tot 2
    assert np.isnan(r2_rows(y, p)[1])


def _unit(difference: float) -> tuple:
    """A unit whose R2 difference is `difference` on every resample of its conditions: two
    conditions of y = (0, 1), the upper row perfect, the lower off by e on every window, so
    any draw has ss_tot = N/4 and the lower row's R2 = 1 - 4e^2 (e = sqrt(difference / 4))."""
    y = np.array([0.0, 1.0, 0.0, 1.0])
    error = (difference / 4) ** 0.5
    return y, y.copy(), y + error * np.array([1, -1, 1, -1]), np.array([0, 0, 1, 1])


def test_three_units_give_the_t_interval_worked_out_by_hand_and_the_bootstrap_alone_is_not_enough():
    """Per-unit differences 0.1, 0.2, 0.3: mean 0.2, sample sd 0.1, so the t-interval is
    0.2 ± t(0.975, 2) 0.1 / sqrt 3 = 0.2 ± 4.302653 x 0.057735 = [-0.0484, 0.4484]. Each unit's
    difference is the same on every draw of its conditions (`_unit`), so the bootstrap
    resamples the units alone: a replicate is the mean of three draws from {0.1, 0.2, 0.3},
    whose extremes 0.1 and 0.3 each come with probability 1/27 (3.7% > 2.5%): the interval
    [0.1, 0.3] excludes 0, the t-interval does not, so the pair is not separated."""
    found = paired_difference("u", "l", [_unit(0.1), _unit(0.2), _unit(0.3)])
    assert found.differences == pytest.approx((0.1, 0.2, 0.3))
    assert found.difference == pytest.approx(0.2)
    assert (found.t_low, found.t_high) == pytest.approx((-0.048414, 0.448414), abs=1e-6)
    assert (found.low, found.high) == pytest.approx((0.1, 0.3))
    assert found.bootstrap_separated and not found.t_separated and not found.separated
    assert (found.units, found.splits, found.windows, found.conditions) == (3, 3, 4, 2)
    assert t_interval(np.array([0.6, 0.7, 0.8]), np.array([0.5, 0.5, 0.5])) == pytest.approx(
        (-0.048414, 0.448414), abs=1e-6
    )


def test_the_probability_of_improvement_counts_units_and_ties_half_with_its_exact_interval():
    """(+, +, -): 2 of 3 units, P = 2/3; its Clopper-Pearson interval has the low end where
    Beta(2, 2)'s CDF 3x^2 - 2x^3 is 0.025 and the high end 0.975^(1/3) = 0.99160. (+, 0, -):
    1.5 of 3 = 0.5, from 1 - 0.975^(1/3) = 0.00840 (the tie a loss) to 0.99160 (a win).
    3 of 3: 1, from 0.025^(1/3) = 0.29240 to 1: three units cannot say more."""
    p, low, high = probability_of_improvement(np.array([0.1, 0.2, -0.1]))
    assert p == pytest.approx(2 / 3) and 3 * low**2 - 2 * low**3 == pytest.approx(0.025)
    assert high == pytest.approx(0.975 ** (1 / 3))
    assert probability_of_improvement(np.array([0.1, 0.0, -0.1])) == pytest.approx(
        (0.5, 1 - 0.975 ** (1 / 3), 0.975 ** (1 / 3))
    )
    assert probability_of_improvement(np.array([0.1, 0.2, 0.3])) == pytest.approx(
        (1.0, 0.025 ** (1 / 3), 1.0)
    )


def test_the_bootstrap_draws_whole_conditions_only():
    """One unit, three conditions whose windows are each one value: A two windows of y = 0
    (upper 0.1, lower 0.3), B three of y = 1 (0.9, 0.6), C one of y = 2 (2.2, 1.5). A draw of
    three conditions is one of 10 multisets; the three of one condition alone (AAA, BBB,
    CCC) have no variance and are dropped, so every replicate is one of 7 values. By hand:
    ABC is the whole fold, y mean 5/6, ss_tot 102/36, RSS 0.09 and 0.91: (0.91 - 0.09) x
    36/102 = 0.289412 (drawn with probability 6/24 of the kept draws); AAB has four windows of
    0 and three of 1, ss_tot 12/7, RSS 0.07 and 0.84: 0.77 x 7/12 = 0.449167. A bootstrap of
    windows one by one would give many more values (e.g. one window of A with all of B)."""
    y = np.array([0.0, 0, 1, 1, 1, 2])
    upper = np.array([0.1, 0.1, 0.9, 0.9, 0.9, 2.2])
    lower = np.array([0.3, 0.3, 0.6, 0.6, 0.6, 1.5])
    condition = np.array([0, 0, 1, 1, 1, 2])
    values = two_level([(y, upper, lower, condition)])
    allowed = set()
    for draw in itertools.combinations_with_replacement(range(3), 3):
        if len(set(draw)) > 1:
            rows = np.concatenate([np.flatnonzero(condition == c) for c in draw])
            allowed.add(round(float(r2_rows(y[rows], upper[rows])[0]
                                    - r2_rows(y[rows], lower[rows])[0]), 9))  # fmt: skip
    assert len(allowed) == 7 and {0.289412, 0.449167} <= {round(v, 6) for v in allowed}
    assert set(np.round(values, 9)) == allowed
    assert values.size == pytest.approx(2000 * 24 / 27, rel=0.05)  # 3 of 27 draws dropped
    assert np.mean(np.isclose(values, 0.82 * 36 / 102)) == pytest.approx(6 / 24, abs=0.03)


def test_separated_only_where_both_intervals_exclude_0():
    """The other way round from the first case: the units agree closely (differences 0.16,
    0.1722, 0.1848, so the t-interval is about [0.14, 0.20]), but within each unit condition
    A favours the upper row and condition B the lower. Unit 1 by hand: A (y 0, 1) has upper
    residuals 0.1 and lower 0.5, B upper 0.5 and lower 0.3; every draw of two conditions has
    ss_tot 1, so AB gives (0.5 + 0.18) - (0.02 + 0.5) = 0.16, AA 2 (0.5 - 0.02) = 0.96 and BB
    2 (0.18 - 0.5) = -0.64. A quarter of each unit's draws are BB: the bootstrap interval
    covers 0, and the pair is not separated."""
    units = []
    for lower_b in (0.3, 0.31, 0.32):
        y = np.array([0.0, 1.0, 0.0, 1.0])
        sign = np.array([1, -1, 1, -1])
        units.append((y, y + sign * np.array([0.1, 0.1, 0.5, 0.5]),
                      y + sign * np.array([0.5, 0.5, lower_b, lower_b]), np.array([0, 0, 1, 1])))  # fmt: skip
    found = paired_difference("u", "l", units)
    assert found.differences == pytest.approx((0.16, 0.1722, 0.1848))
    assert 0.14 < found.t_low < found.t_high < 0.21 and found.t_separated
    assert found.low < 0 < found.high and not found.separated
    assert found.p_better == 1.0


def test_one_unit_has_no_t_interval_and_is_never_separated():
    found = paired_difference("u", "l", [_unit(0.3)])
    assert (found.low, found.high) == pytest.approx((0.3, 0.3))  # excludes 0 ...
    assert np.isnan(found.t_low) and not found.separated  # ... but there is no t-interval
    assert "t none (1 unit)" in found.text()
    y, upper, lower, _ = _unit(0.3)  # all four windows in one condition: one possible draw
    values = two_level([(y, upper, lower, np.zeros(4, dtype=np.int64))], replicates=50)
    assert values == pytest.approx(np.full(50, 0.3))


def _noisy(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth, a prediction and each window's condition (eight, in turn)."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, 1, n)
    return y, y + rng.normal(0, 0.2, n), np.arange(n) % 8


def test_identical_rows_differ_by_exactly_zero_when_paired():
    """Two rows with the same predictions: every paired replicate scores both on the same
    windows, so both intervals are [0, 0] exactly and every unit is a tie (P = 1/2). A
    bootstrap that drew the windows of each row on its own (pairing broken) would give a
    wide interval around 0 here."""
    units = [(y, p, p.copy(), c) for y, p, c in map(_noisy, range(3))]
    found = paired_difference("u", "l", units)
    assert (found.difference, found.low, found.high) == (0.0, 0.0, 0.0)
    assert (found.t_low, found.t_high, found.p_better) == (0.0, 0.0, 0.5)
    assert not found.separated and found.replicates == 2000


def test_a_small_steady_advantage_is_separated_only_because_of_the_pairing():
    """The lower row's errors are the upper row's, 10% larger, on every window: on any
    common resample its residual sum of squares is 1.21 times the upper's, so the difference
    is small but positive in every replicate and every unit. Drawn apart, the windows' own
    difficulty (varying far more than 10%) would swamp it."""
    units = [(y, p, p + 0.1 * (p - y), c) for y, p, c in map(_noisy, range(3))]
    found = paired_difference("u", "l", units)
    assert 0 < found.low < found.difference < found.high < 0.2
    assert 0 < found.t_low < found.difference < found.t_high < 0.2
    assert found.separated and found.p_better == 1.0


def test_the_result_is_the_same_every_time():
    units = [(y, p, _noisy(s + 10)[1], c) for s, (y, p, c) in enumerate(map(_noisy, range(2)))]
    assert paired_difference("u", "l", units) == paired_difference("u", "l", units)


def _predictions(y: np.ndarray, p: np.ndarray, order=None, first: int = 0) -> pd.DataFrame:
    """predictions.csv of windows in eight conditions, their frames from `first` on (another
    `first` is another split's test fold)."""
    frame = pd.DataFrame({"condition": [f"c{i % 8}" for i in range(len(y))],
                          "frame": first + np.arange(len(y)), "y_true": y, "y_pred": p})  # fmt: skip
    return frame if order is None else frame.iloc[order].reset_index(drop=True)


def test_align_matches_windows_by_condition_and_frame_not_by_position():
    y, p, _ = _noisy(1, 10)
    shuffled = _predictions(y, p, order=np.random.default_rng(0).permutation(10))
    truth, upper, lower, condition = align(_predictions(y, p), shuffled)
    # In (condition, frame) order: c0's frames 0 and 8, c1's 1 and 9, then c2 .. c7.
    order = [0, 8, 1, 9, 2, 3, 4, 5, 6, 7]
    assert np.array_equal(upper, lower) and np.array_equal(truth, y[order])
    assert condition.tolist() == [0, 0, 1, 1, 2, 3, 4, 5, 6, 7]
    other = _predictions(y + 1, p)
    with pytest.raises(ValueError, match="disagree"):
        align(_predictions(y, p), other)
    with pytest.raises(ValueError, match="predictions.csv has no column condition"):
        align(_predictions(y, p).drop(columns="condition"), shuffled)


def test_compare_rows_uses_the_seeds_both_rows_have_and_counts_their_splits():
    """Seeds 1 and 2 are the units both rows have; their test folds differ (other frames),
    so they are two splits. The same windows for both seeds (runs made when every seed
    shared one split) are one."""
    y, p, _ = _noisy(2)
    found = compare_rows("u", "l", {0: _predictions(y, p), 1: _predictions(y, p),
                                    2: _predictions(y, p, first=500)},
                         {1: _predictions(y, p), 2: _predictions(y, p, first=500)})  # fmt: skip
    assert (found.units, found.splits, found.windows, found.conditions) == (2, 2, len(y), 8)
    shared = compare_rows("u", "l", {0: _predictions(y, p), 1: _predictions(y, p)},
                          {0: _predictions(y, p), 1: _predictions(y, p)})  # fmt: skip
    assert (shared.units, shared.splits) == (2, 1)


def test_mean_interval_is_the_student_t_interval():
    mean, low, high = mean_interval([1.0, 2.0, 3.0])
    # sem = 1 / sqrt(3), t(0.975, 2) = 4.302653
    assert mean == 2.0 and high - mean == pytest.approx(4.302653 / 3**0.5, rel=1e-6)
    assert np.isnan(mean_interval([1.0])[1])


# --------------------------------------------------------------------------- the page


class MemorySource:
    """Runs in memory: id -> (metrics, predictions); every run of one seed shares windows."""

    def __init__(self, runs: dict[str, tuple[dict, pd.DataFrame | None]]) -> None:
        self.runs = runs

    def find(self, shown_id):
        if shown_id not in self.runs:
            return None
        tags = {"bench.data_name": "synthetic-smoke", "bench.data_hash": "ab" * 32,
                "bench.git_commit": "c0ffee", "bench.timing_cpu": "Test CPU"}  # fmt: skip
        return StoredRun(f"store-{shown_id}", "7", self.runs[shown_id][0], tags, 1_700_000_000_000)

    def predictions(self, run):
        return self.runs[run.run_id.removeprefix("store-")][1]

    def history(self, run):
        return pd.DataFrame({"epoch": [1, 2], "val_r2": [0.1, 0.4], "seconds": [3.0, 6.5]})


def _table_files(tmp_path, with_holdout: bool = True):
    """results/smoke/table1.csv with rows a, b, e (three seeds each) and a hold-out table
    of two rows; the runs: a far below, b and e close (e slightly better)."""
    folder = tmp_path / "results" / "smoke"
    folder.mkdir(parents=True)
    runs, lines = {}, []
    quality = {"a": 0.9, "b": 0.12, "e": 0.1}  # noise on the prediction
    for key, noise in quality.items():
        ids = []
        for seed in range(3):
            y, _, _ = _noisy(seed, 80)
            p = y + np.random.default_rng(1000 + seed * 7 + len(key) + ord(key)).normal(
                0, noise, len(y)
            )
            run_id = f"{key}{seed}" + "0" * 30
            ids.append(run_id)
            runs[run_id] = ({"test_r2": float(r2_rows(y, p)[0])},
                            _predictions(y, p, first=1000 * seed))  # each seed its split  # fmt: skip
        r2 = [runs[i][0]["test_r2"] for i in ids]
        lines.append({"key": key, "label": f"({key}) model {key}", "run_ids": ";".join(ids),
                      "r2": np.mean(r2), "r2_std": np.std(r2, ddof=1), "r2_paper": 0.5,
                      "training": "epochs 2, 2, 2 of 2; budget 3/3", "infer_s": 0.001,
                      "infer_s_b1": 0.002, "infer_s_paper": 0.003})  # fmt: skip
    pd.DataFrame(lines).to_csv(folder / "table1.csv", index=False)
    if with_holdout:
        held = []
        for key in ("resnet50-objectsponge", "resnet50-lux550"):
            runs[key + "x" * 8] = ({"test_r2": 0.3}, None)
            held.append({"key": key, "label": key, "run_ids": key + "x" * 8, "r2": 0.3})
        pd.DataFrame(held).to_csv(folder / "tableholdout_seeds1.csv", index=False)
    (folder / "fidelity.md").write_text("# Fidelity\n\n| Model | R2 quick | R2 long |\n|---|---|"
                                        "---|\n| m1 | 0.5 | 0.7 |\n| m2 | 0.4 | 0.8 |\n\n"
                                        "Kendall's tau: **-1.0**\n")  # fmt: skip
    (folder / "budget.md").write_text("# Four times the budget\n\n| Model | R2 quick | R2 long |"
                                      "\n|---|---|---|\n| m1 | 0.6 | 0.9 |\n")  # fmt: skip
    return folder, MemorySource(runs)


def test_table_files_are_found_in_section_order_with_their_split_and_seeds(tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    for name in ("tableholdout_seeds1", "table2", "table1_grouped", "table1", "tablex", "notes",
                 "table1_reference", "table1_reference_budget_curve", "table1_paper_setting",
                 "table1_grouped_reference"):  # fmt: skip
        (folder / f"{name}.csv").write_text("key\n")
    found = [(p.stem, n, split, seeds) for p, n, split, seeds in table_files(folder)]
    assert found == [("table1", "1", "random", None), ("table1_paper_setting", "1", "random", None),
                     ("table1_reference", "1", "random", None),
                     ("table1_grouped", "1", "grouped", None),
                     ("table1_grouped_reference", "1", "grouped", None),
                     ("table2", "2", "random", None), ("tableholdout_seeds1", "holdout",
                                                       "random", 1)]  # fmt: skip
    titles = [
        ReportTable(p.stem, n, split, 3, None).title for p, n, split, _ in table_files(folder)
    ]
    assert titles[1:5] == ["Table 1, the paper's setting", "Table 1, at the certified reference",
                           "Table 1 (grouped split)",
                           "Table 1, at the certified reference (grouped split)"]  # fmt: skip


def test_a_seed_read_from_its_reference_run_has_the_budgets_numbers_and_predictions():
    stored = StoredRun("r1", "1", {"test_r2": 0.9, "budget_12/test_r2": 0.7,
                                   "budget_12/test_pred_spread": 0.001}, {"bench.collapsed": "false"})  # fmt: skip
    read = stored.at_budget(12)
    assert read.metrics == {"test_r2": 0.7, "test_pred_spread": 0.001}
    assert read.tags["bench.collapsed"] == "true"  # constant at 12 epochs, not at the end
    assert read.predictions_artifact == "budgets/e12/predictions.csv"
    assert stored.predictions_artifact == "predictions.csv"


def test_pairs_and_sentences_name_what_is_separated(tmp_path):
    folder, source = _table_files(tmp_path)
    table = read_tables(folder, source)[0]
    found = {p.name: p for p in pairs(table)}
    assert list(found) == ["e vs b", "b vs a", "e vs a"]  # neighbours, then the top row
    assert [p.neighbours for p in found.values()] == [True, True, False]
    assert found["b vs a"].comparison.separated and found["b vs a"].holds == 3
    assert (found["b vs a"].comparison.units, found["b vs a"].comparison.splits) == (3, 3)
    text = " ".join(sentences(table, list(found.values())))
    assert text.startswith("(e) model e leads with a mean test R2 of")
    assert ("Separated from the next row down (both the Student-t interval over 3 units "
            "(seeds, each with its own split) and the paired bootstrap over units and "
            "recording conditions exclude 0): (b) over (a), +") in text  # fmt: skip
    apart = found["b vs a"].comparison
    assert (f"(b) over (a), {apart.difference:+.3f}, t [{apart.t_low:+.3f}, "
            f"{apart.t_high:+.3f}], bootstrap [{apart.low:+.3f}, {apart.high:+.3f}], "
            "P(A>B) 1.00 [0.29, 1.00], 3 of 3 seeds") in text  # fmt: skip
    html = pairs_table(list(found.values()))
    assert "<th>95% t-interval (units)</th>" in html and "<th>P(A&gt;B) [95% exact]</th>" in html
    assert "3 unit(s) (seeds; 3 distinct split(s)), ≥ 80 test windows in ≥ 8 conditions" in html
    assert html.count(">separated<") == sum(p.comparison.separated for p in found.values())


def test_the_sentences_say_when_one_unit_cannot_separate_or_the_seeds_shared_a_split():
    """One seed: no t-interval, so no pair is separated however far apart. Three seeds
    tested on the same windows (runs made before each seed drew its split): the sentence
    says the split's variance is in no interval."""
    from bench.report.compare import Pair, design

    y, p, c = _noisy(0)
    rows = [SimpleNamespace(key=k) for k in "ul"]
    one = Pair(*rows, True, 1, 1, paired_difference("u", "l", [(y, y.copy(), p, c)]))
    assert not one.comparison.separated and one.comparison.low > 0
    assert design([one]) == "1 unit (seeds, each with its own split)"
    units = [(y, y.copy(), p, c)] * 3
    shared = Pair(*rows, True, 3, 3, paired_difference("u", "l", units, splits=1))
    assert design([shared]) == "3 units (seeds on one shared split: its variance is in no interval)"


def test_the_page_has_every_section_its_assets_and_no_network(tmp_path):
    folder, source = _table_files(tmp_path)
    (folder / "report" / "png").mkdir(parents=True)
    old = folder / "report" / "png" / "gone-study.png"  # an earlier page's, of a study now gone
    old.write_bytes(b"\x89PNG")
    seen = []
    page = build_report("smoke", results=tmp_path / "results", source=source,
                        checker=lambda n, split, seeds: seen.append((n, seeds)) or
                        {"a": "current", "b": "stale (seed 0: code fingerprint changed)"})  # fmt: skip
    out = folder / "report"
    assert page == out / "index.html" and seen == [("1", None), ("holdout", 1)]
    html = page.read_text()
    ids = re.findall(r'<section id="([^"]+)"', html)
    # The budget study (budget.md) beside the budget curves: its own id and chart.
    assert ids == ["table1", "tableholdout_seeds1", "budget", "latency", "fidelity",
                   "budget-study"]  # fmt: skip
    assert {"png/budget.png", "png/budget-study.png"} <= set(re.findall(r'<img src="([^"]+)"',
                                                                        html))  # fmt: skip
    assert (out / "plotly.min.js").stat().st_size > 1_000_000
    for png in re.findall(r'<img src="([^"]+)"', html):
        assert (out / png).is_file(), png
    assert not old.exists()  # removed: no section shows it
    assert sorted(p.name for p in (out / "png").iterdir()) == sorted(
        png.rsplit("/", 1)[-1] for png in re.findall(r'<img src="([^"]+)"', html)
    )
    sources = re.findall(r'(?:src|href)="([^"#]+)"', html)
    assert not [s for s in sources if "://" in s], "nothing may come from the network"
    assert 'src="plotly.min.js"' in html and "cdn" not in html.lower()
    assert "Heatmap" in html or '"type":"heatmap"' in html
    assert '<span class="stale"' in html and "1 current, 1 stale" in html
    # without --tracking-ui and without an export, a run has no link
    assert "s0 <a " not in html


def test_a_study_naming_runs_the_store_lacks_says_so_first(tmp_path):
    folder, source = _table_files(tmp_path)
    known, unknown = "a0" + "0" * 30, "f" * 32  # a Table 1 run in the store, and one not
    (folder / "precision.md").write_text(
        "# Precision\n\n| Model | R2 fp32 | R2 bf16 | runs |\n|---|---|---|---|\n"
        f"| m1 | 0.5 | 0.4 | {known}, {unknown} |\n"
    )
    html = build_report("smoke", results=tmp_path / "results", source=source,
                        checker=None).read_text()  # fmt: skip
    precision = html[html.index('<section id="precision"') :]
    precision = precision[: precision.index("</section>")]
    note = re.findall(r'<p class="stale">(.*?)</p>', precision)
    assert note == ["1 of the 2 runs that <code>precision.md</code> names are not in the "
                    "tracking store this page was built from (an older computation's, or never "
                    "exported): its numbers are as the file recorded them, and no run on this "
                    "page backs them."]  # fmt: skip
    assert precision.index('class="stale"') < precision.index("<table")  # said first
    fidelity = html[html.index('<section id="fidelity"') :]
    assert 'class="stale"' not in fidelity[: fidelity.index("</section>")]  # names no run


def test_runs_link_to_their_run_json_or_to_the_tracking_ui(tmp_path):
    folder, source = _table_files(tmp_path, with_holdout=False)
    exported = folder / "runs" / ("a0" + "0" * 30)
    exported.mkdir(parents=True)
    (exported / "run.json").write_text("{}")
    page = build_report("smoke", results=tmp_path / "results", source=source, checker=None)
    assert f'href="../runs/a0{"0" * 30}/run.json"' in page.read_text()
    page = build_report("smoke", results=tmp_path / "results", source=source, checker=None,
                        tracking_ui="http://127.0.0.1:5000/")  # fmt: skip
    assert (
        f'href="http://127.0.0.1:5000/#/experiments/7/runs/store-a0{"0" * 30}"' in page.read_text()
    )
    assert "not checked" in page.read_text()


@pytest.mark.parametrize(("argv", "named"), [
    (["--tracking-ui", "ftp://host"], "--tracking-ui"),
    (["--profile", "nope"], "--profile"),
    (["--results", "/nonexistent/results"], "--results"),
])  # fmt: skip
def test_bench_report_refuses_a_bad_argument_naming_it(argv, named, capsys):
    assert main(["report", *argv]) == 2
    assert named in capsys.readouterr().err


def test_the_tables_check_is_read_back_per_file_and_row(monkeypatch, tmp_path):
    """The paper tables on the random split are checked in one `check("all")` call."""
    import bench.tables.regeneration as tables_cli
    from bench.report.provenance import check_table

    calls = []

    def fake_check(which, *, say, **options):
        calls.append(which)
        say(f"{tmp_path}/quick/table1.csv:")
        say("  a: current")
        say("  b: stale (seed 0: data hash changed (1 -> 2))")
        say(f"{tmp_path}/quick/table2.csv: missing (no committed table to check)")
        return False

    monkeypatch.setattr(tables_cli, "check", fake_check)
    checker = check_table(tmp_path, "quick")
    assert checker("1", "random", None) == {"a": "current",
                                            "b": "stale (seed 0: data hash changed (1 -> 2))"}  # fmt: skip
    assert checker("2", "random", None)["*"].endswith("missing (no committed table to check)")
    checker("holdout", "random", 1)
    assert calls == ["all", "holdout"]
