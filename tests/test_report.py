"""`bench report` (bench.report): the paired two-level bootstrap on cases worked out by hand,
the comparisons and sentences, and the page built from tiny in-memory tables and runs.

Nothing here trains or opens a tracking store: the runs come from an in-memory `Source`.
The page in a real browser is tests/e2e/test_report.py.
"""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.report import build_report
from bench.report.bootstrap import align, compare_rows, paired_difference, r2_rows, two_level
from bench.report.compare import mean_interval, pairs, sentences
from bench.report.runs import StoredRun, read_tables, table_files

# --------------------------------------------------------------------------- the bootstrap


def test_r2_rows_is_r2_and_nan_without_variance():
    y = np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]])
    p = np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    assert r2_rows(y, p)[0] == pytest.approx(1 - 1 / 2)  # ss_res 1, ss_tot 2
    assert np.isnan(r2_rows(y, p)[1])


def test_two_seeds_of_two_windows_give_the_interval_worked_out_by_hand():
    """Two windows per seed, y = (0, 1). A resample of two windows is either both the same
    window (no variance: R2 undefined, the replicate dropped) or both windows, whose R2 is
    the full seed's. So each seed's difference is fixed: seed 0, upper perfect (R2 1) and
    lower (0.5, 0.5): R2 = 1 - 0.5 / 0.5 = 0, difference 1; seed 1, lower (0.25, 0.75):
    R2 = 1 - 0.125 / 0.5 = 0.75, difference 0.25. Resampling the two seeds gives the mean
    1 (1/4), 0.625 (1/2) or 0.25 (1/4): the 2.5% and 97.5% points are 0.25 and 1."""
    y = np.array([0.0, 1.0])
    seeds = [(y, y.copy(), np.array([0.5, 0.5])), (y, y.copy(), np.array([0.25, 0.75]))]
    found = paired_difference("u", "l", seeds)
    assert found.difference == pytest.approx(0.625)
    assert (found.low, found.high) == pytest.approx((0.25, 1.0))
    assert found.separated
    values = two_level(seeds)
    assert set(np.round(values, 12)) == {0.25, 0.625, 1.0}
    assert np.mean(values == 0.625) == pytest.approx(0.5, abs=0.05)


def _noisy(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, 1, n)
    return y, y + rng.normal(0, 0.2, n)


def test_identical_rows_differ_by_exactly_zero_when_paired():
    """Two rows with the same predictions: every paired replicate scores both on the same
    windows, so the interval is [0, 0] exactly. A bootstrap that drew the windows of each
    row on its own (pairing broken) would give a wide interval around 0 here."""
    seeds = []
    for s in range(3):
        y, p = _noisy(s)
        seeds.append((y, p, p.copy()))
    found = paired_difference("u", "l", seeds)
    assert (found.difference, found.low, found.high) == (0.0, 0.0, 0.0)
    assert not found.separated and found.replicates == 2000


def test_a_small_steady_advantage_is_separated_only_because_of_the_pairing():
    """The lower row's errors are the upper row's, 10% larger, on every window: on any
    common resample its residual sum of squares is 1.21 times the upper's, so the difference
    is small but positive in every replicate. Drawn apart, the windows' own difficulty
    (varying far more than 10%) would swamp it."""
    seeds = []
    for s in range(3):
        y, p = _noisy(s)
        seeds.append((y, p, p + 0.1 * (p - y)))
    found = paired_difference("u", "l", seeds)
    assert 0 < found.low < found.difference < found.high < 0.2
    assert found.separated


def test_the_result_is_the_same_every_time():
    seeds = [(*_noisy(s), _noisy(s + 10)[1]) for s in range(2)]
    assert paired_difference("u", "l", seeds) == paired_difference("u", "l", seeds)


def _predictions(y: np.ndarray, p: np.ndarray, order=None) -> pd.DataFrame:
    frame = pd.DataFrame({"condition": ["c"] * len(y), "frame": np.arange(len(y)),
                          "y_true": y, "y_pred": p})  # fmt: skip
    return frame if order is None else frame.iloc[order].reset_index(drop=True)


def test_align_matches_windows_by_condition_and_frame_not_by_position():
    y, p = _noisy(1, 10)
    shuffled = _predictions(y, p, order=np.random.default_rng(0).permutation(10))
    truth, upper, lower = align(_predictions(y, p), shuffled)
    assert np.array_equal(upper, lower) and np.array_equal(truth, y)
    other = _predictions(y + 1, p)
    with pytest.raises(ValueError, match="disagree"):
        align(_predictions(y, p), other)


def test_compare_rows_uses_the_seeds_both_rows_have():
    y, p = _noisy(2)
    found = compare_rows("u", "l", {0: _predictions(y, p), 1: _predictions(y, p)},
                         {1: _predictions(y, p), 2: _predictions(y, p)})  # fmt: skip
    assert found.seeds == 1 and found.windows == len(y)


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
            y, _ = _noisy(seed, 80)
            p = y + np.random.default_rng(1000 + seed * 7 + len(key) + ord(key)).normal(
                0, noise, len(y)
            )
            run_id = f"{key}{seed}" + "0" * 30
            ids.append(run_id)
            runs[run_id] = ({"test_r2": float(r2_rows(y, p)[0])}, _predictions(y, p))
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
    for name in ("tableholdout_seeds1", "table2", "table1_grouped", "table1", "tablex", "notes"):
        (folder / f"{name}.csv").write_text("key\n")
    found = [(p.stem, n, split, seeds) for p, n, split, seeds in table_files(folder)]
    assert found == [("table1", "1", "random", None), ("table1_grouped", "1", "grouped", None),
                     ("table2", "2", "random", None), ("tableholdout_seeds1", "holdout",
                                                       "random", 1)]  # fmt: skip


def test_pairs_and_sentences_name_what_is_separated(tmp_path):
    folder, source = _table_files(tmp_path)
    table = read_tables(folder, source)[0]
    found = {p.name: p for p in pairs(table)}
    assert list(found) == ["e vs b", "b vs a", "e vs a"]  # neighbours, then the top row
    assert [p.neighbours for p in found.values()] == [True, True, False]
    assert found["b vs a"].comparison.separated and found["b vs a"].holds == 3
    text = " ".join(sentences(table, list(found.values())))
    assert text.startswith("(e) model e leads with a mean test R2 of")
    assert "Separated from the next row down" in text and "(b) over (a)" in text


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
