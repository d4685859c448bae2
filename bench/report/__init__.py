"""The results page (`bench report`): one self-contained static page per profile, built from
the same tracked runs as the tables, at the tables' layer (it reads `bench.tables` and below).

- `bench.report.runs`: the committed tables and, per row and seed, its run in the store;
- `bench.report.bootstrap`: the paired two-level bootstrap of a difference in test R2;
- `bench.report.compare`: which pairs are compared, and the sentences about them;
- `bench.report.charts`: the Plotly charts and their PNG fallbacks;
- `bench.report.provenance`: the header's facts and the tables' `--check` status;
- `bench.report.page`: the HTML; `bench.report.build`: `build_report`, which writes it.
"""

from bench.report.build import build_report

__all__ = ["build_report"]
