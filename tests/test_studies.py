"""The rank agreement of the fidelity study, by hand."""

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "studies", Path(__file__).resolve().parent.parent / "benchmarks" / "studies.py"
)
studies = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(studies)


def test_kendall_tau_by_hand():
    assert studies.kendall_tau(["a", "b", "c"], ["a", "b", "c"]) == 1.0
    assert studies.kendall_tau(["a", "b", "c"], ["c", "b", "a"]) == -1.0
    # (a, b) swapped, (a, c) and (b, c) kept: (2 - 1) / 3
    assert studies.kendall_tau(["a", "b", "c"], ["b", "a", "c"]) == pytest.approx(1 / 3)
    # four items, one adjacent swap: 5 concordant of 6 pairs -> (5 - 1) / 6
    assert studies.kendall_tau(list("abcd"), list("abdc")) == pytest.approx(4 / 6)
