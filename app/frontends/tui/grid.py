"""Aligned columns drawn as one styled Text, for the tables the operator's screen redraws many
times a second (joints, rig, episodes).

Rich's Table measures every cell of every column on each draw; at 10 Hz those three tables took
about half of the TUI's CPU, and the TUI shares the machine with the recording. The layout here is
the one those tables used (no box, one space of padding each side of a cell, the header dim), from
the cells' own widths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from rich.cells import cell_len
from rich.text import Text

CELL_PADDING = 1  # spaces each side of a cell


@dataclass(frozen=True)
class GridColumn:
    header: str
    justify: Literal["left", "right", "center"] = "left"
    style: str = ""
    # Takes the width the others leave and is cut with an ellipsis when there is too little.
    flexible: bool = False


def column_widths(columns: Sequence[GridColumn], cells: Sequence[Sequence[Text]], width: int | None) -> list[int]:
    """Each column as wide as its widest cell (header included). Given a `width` to fill, the spare
    goes to the flexible column, or is shared by all in proportion to their widths when none is;
    a shortfall is taken from the flexible column (down to one cell)."""
    natural = [max([cell_len(c.header)] + [row[i].cell_len for row in cells]) for i, c in enumerate(columns)]
    if width is None or not columns:
        return natural
    spare = width - (sum(natural) + 2 * CELL_PADDING * len(columns))
    flexible = [i for i, c in enumerate(columns) if c.flexible]
    widths = list(natural)
    if spare < 0 and flexible:
        i = flexible[0]
        widths[i] = max(1, widths[i] + spare)
    elif spare > 0 and flexible:
        widths[flexible[0]] += spare
    elif spare > 0:
        # Shared as Rich's expanded tables share it: column by column, each its share of what is
        # left (rounded up), by its width with padding, so the screen keeps its look.
        weights = [w + 2 * CELL_PADDING for w in natural]
        weight_left, spare_left = sum(weights), spare
        for i, weight in enumerate(weights):
            share = math.ceil(weight * spare_left / weight_left)
            widths[i] += share
            weight_left -= weight
            spare_left -= share
    return widths


def _fitted(cell: Text, column: GridColumn, width: int) -> Text:
    text = Text(style=column.style)  # under the cell's own styles
    text.append_text(cell)
    if text.cell_len > width:
        text.truncate(width, overflow="ellipsis")
    gap = width - text.cell_len
    if column.justify == "right":
        text.pad_left(gap)
    elif column.justify == "center":
        text.pad_left(gap // 2)
        text.pad_right(gap - gap // 2)
    else:
        text.pad_right(gap)
    return text


def text_grid(columns: Sequence[GridColumn], rows: Sequence[Sequence[str | Text]], width: int | None = None,
              *, header_style: str = "dim") -> Text:
    """`rows` (cells as strings or Texts, one per column) under the columns' headers, as lines of
    one Text; `width` (the widget's) to fill, else each column at its natural width."""
    cells = [[c if isinstance(c, Text) else Text(c) for c in row] for row in rows]
    for row in cells:
        if len(row) != len(columns):
            raise ValueError(f"a row of {len(row)} cells for {len(columns)} columns")
    widths = column_widths(columns, cells, width)
    pad = " " * CELL_PADDING
    grid = Text(no_wrap=True, overflow="ellipsis", end="")
    header = [Text(c.header, style=header_style) for c in columns]
    for n, row in enumerate([header, *cells]):
        if n:
            grid.append("\n")
        for column, cell, w in zip(columns, row, widths, strict=True):
            grid.append(pad)
            grid.append_text(_fitted(cell, column, w))
            grid.append(pad)
    return grid
