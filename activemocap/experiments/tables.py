"""The markdown tables of both evals: rows and columns only for what ran, a Total that says what it is over.

A cell is the mean ± the population std over seeds of the episode errors of one row (a policy) and
one column (a motion); a cell of one seed shows the mean alone (a "± 0.000" would claim a spread
nobody measured). The Total column appears with two or more motions: the mean over the motions
of the row's cells (the paper's Total), ± the std over seeds of each seed's mean over the motions
(the seeds that ran every motion of the row); a row that misses a motion has no Total.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Cell:
    """mean +/- std (population, over the values: one per episode) of the episode errors, metres; n values;
    ``by_seed``: ((seed, the mean of that seed's values), ...), for the Total's spread over seeds."""

    mean_m: float
    std_m: float
    n: int
    by_seed: tuple[tuple[int, float], ...] = ()

    def text(self) -> str:
        if not self.n or not math.isfinite(self.mean_m):
            return "–"
        return f"{self.mean_m:.3f} ± {self.std_m:.3f}" if self.n > 1 else f"{self.mean_m:.3f}"


def cell(values_by_seed: dict[int, list[float]]) -> Cell:
    """A :class:`Cell` of ``{seed: [episode errors]}``."""
    values = [v for vs in values_by_seed.values() for v in vs]
    if not values:
        return Cell(float("nan"), 0.0, 0)
    return Cell(float(np.mean(values)), float(np.std(values)), len(values),
                tuple((int(s), float(np.mean(vs))) for s, vs in sorted(values_by_seed.items()) if vs))


def summary_table(entries) -> dict[str, dict[str, Cell]]:
    """{row: {column: Cell}} of ``(row, column, seed, error_m)`` entries."""
    table: dict[str, dict[str, dict[int, list[float]]]] = {}
    for row, column, seed, value in entries:
        table.setdefault(row, {}).setdefault(column, {}).setdefault(int(seed), []).append(float(value))
    return {r: {c: cell(by_seed) for c, by_seed in cols.items()} for r, cols in table.items()}


def total(cells: list[Cell]) -> Cell:
    """The Total of a row's cells (one per motion): the mean of their means, ± the std over the seeds that ran
    every motion of each such seed's mean over the motions; "–" when a motion has no cell."""
    if not cells or any(c.n == 0 for c in cells):
        return Cell(float("nan"), 0.0, 0)
    common = set.intersection(*(set(s for s, _ in c.by_seed) for c in cells)) if all(c.by_seed for c in cells) else set()
    per_seed = [float(np.mean([dict(c.by_seed)[s] for c in cells])) for s in sorted(common)]
    return Cell(float(np.mean([c.mean_m for c in cells])), float(np.std(per_seed)) if per_seed else 0.0, max(len(per_seed), 1))


def markdown_table(summary: dict[str, dict[str, Cell]], columns: list[str], rows: list[str], title: str,
                   labels: dict[str, str] | None = None, first: str = "Policy") -> str:
    """``### title`` and a markdown table: one row per entry of ``rows`` that ``summary`` holds, one column per entry of
    ``columns`` that some row holds, and a Total (:func:`total`) with two or more columns; "" when no row has data."""
    labels = labels or {}
    present = [r for r in rows if any(c.n for c in summary.get(r, {}).values())]
    columns = [c for c in columns if any(summary[r].get(c) is not None and summary[r][c].n for r in present)]
    if not present or not columns:
        return ""
    with_total = len(columns) > 1
    head = f"| {first} | " + " | ".join(columns) + (" | Total |" if with_total else " |")
    lines = [f"### {title}", "", head, "|---|" + "---|" * (len(columns) + with_total)]
    for r in present:
        cells = [summary[r].get(c, Cell(float("nan"), 0.0, 0)) for c in columns]
        line = f"| {labels.get(r, r)} | " + " | ".join(c.text() for c in cells)
        lines.append(line + (f" | {total(cells).text()} |" if with_total else " |"))
    if with_total:
        lines += ["", f"Total: the mean over the {len(columns)} motions; ± the std over seeds of each seed's mean over "
                      "the motions (seeds that ran all of them)."]
    return "\n".join(lines) + "\n"


def completeness_line(done: int, planned: int, failed: int = 0, resumed: int = 0) -> str:
    """What a table's reader must know first: how many of the planned episodes it holds ("" when all)."""
    if done == planned and not resumed:
        return ""
    if done == planned:
        return f"All {planned} episodes ({resumed} of them kept from an earlier run of the same settings, `--resume`)."
    missing = [f"{failed} failed"] if failed else []
    if planned - done - failed > 0:
        missing.append(f"{planned - done - failed} not run: the run was stopped")
    return (f"**Incomplete: {done} of {planned} episodes** ({'; '.join(missing)}); the tables hold only the episodes "
            f"that finished, and `--resume` runs the rest.")
