"""Tables as typed rows, shown to people (Markdown, printed text) and written as CSV beside them.

A ``Table`` holds a header and rows of cells; the CSV and the Markdown are written from the same
cells, so their numbers agree by construction. Cells are

* str, int, float, bool;
* ``Interval``: a value with its 95% interval, shown "0.500 [0.237, 0.763]", three CSV columns
  (NAME, NAME low, NAME high);
* ``Share``: a count out of a total, shown "3 (30.0%)", two CSV columns (NAME: the count, NAME
  share: the fraction in [0, 1]);
* None: no value, shown "-", an empty CSV cell.

CSV floats are written at full precision (``repr``), NaN as an empty cell.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os


@dataclasses.dataclass(frozen=True)
class Interval:
    """A value with its interval [low, high]; ``digits``: decimals shown in Markdown."""
    value: float
    low: float
    high: float
    digits: int = 3

    def text(self) -> str:
        if not math.isfinite(self.value):
            return "-"
        d = self.digits
        if not (math.isfinite(self.low) and math.isfinite(self.high)):  # a figure without one
            return f"{self.value:.{d}f}"
        return f"{self.value:.{d}f} [{self.low:.{d}f}, {self.high:.{d}f}]"


@dataclasses.dataclass(frozen=True)
class Share:
    """``count`` episodes of ``total``."""
    count: int
    total: int

    @property
    def fraction(self) -> float:
        return self.count / self.total if self.total else math.nan

    def text(self) -> str:
        return f"{self.count} ({100 * self.fraction:.1f}%)"


@dataclasses.dataclass
class Table:
    """``name``: the CSV's file stem; ``header``: one name per column; ``rows``: lists of cells
    (module docstring), as many as the header has columns; ``intervals`` / ``shares``: the
    columns of Interval / Share cells (or None), named so that even an empty table's CSV has
    its columns."""
    name: str
    header: list[str]
    rows: list[list]
    intervals: tuple[str, ...] = ()
    shares: tuple[str, ...] = ()

    def markdown(self) -> str:
        """A GitHub Markdown table; the first column left-aligned, the others right-aligned."""
        lines = ["| " + " | ".join(self.header) + " |",
                 "|" + "|".join([":---"] + ["---:"] * (len(self.header) - 1)) + "|"]
        lines += ["| " + " | ".join(map(_text, row)) + " |" for row in self.rows]
        return "\n".join(lines)

    def _kind(self, column: str):
        return Interval if column in self.intervals else Share if column in self.shares else None

    def csv_header(self) -> list[str]:
        """The CSV's column names: an Interval column takes three, a Share column two."""
        return [name + part for name in self.header for part in _PARTS[self._kind(name)]]

    def csv_rows(self) -> list[list[str]]:
        return [[v for name, cell in zip(self.header, row)
                 for v in _csv_cells(cell, self._kind(name))] for row in self.rows]

    def write_csv(self, folder: str) -> str:
        """Writes ``folder``/NAME.csv (replacing the file whole); returns its path."""
        path = os.path.join(folder, f"{self.name}.csv")
        with open(path + ".tmp", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.csv_header())
            w.writerows(self.csv_rows())
        os.replace(path + ".tmp", path)
        return path


# CSV column-name suffixes per column kind
_PARTS = {Interval: ("", " low", " high"), Share: ("", " share"), None: ("",)}


def _text(cell) -> str:
    if cell is None:
        return "-"
    if isinstance(cell, (Interval, Share)):
        return cell.text()
    return str(cell)


def _number(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ""


def _csv_cells(cell, kind) -> list[str]:
    """One cell of a column of ``kind`` (Interval, Share or None) as its CSV strings; TypeError
    for a cell of another kind (an Interval outside an interval column, ...)."""
    if cell is None:
        return [""] * len(_PARTS[kind])
    if not isinstance(cell, kind or (str, int, float)):
        raise TypeError(f"a {type(cell).__name__} cell in a column of "
                        f"{kind.__name__ if kind else 'plain'} cells")
    if isinstance(cell, Interval):
        return [_number(cell.value), _number(cell.low), _number(cell.high)]
    if isinstance(cell, Share):
        return [str(cell.count), _number(cell.fraction)]
    if isinstance(cell, bool):
        return ["true" if cell else "false"]
    if isinstance(cell, float):
        return [_number(cell)]
    return [str(cell)]
