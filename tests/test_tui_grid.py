"""The TUI's text grid: the layout of the Rich tables it replaces (character for character), the
spare width to the flexible column, an ellipsis when there is too little, the cells' own styles."""

from __future__ import annotations

import pytest
from rich.console import Console
from rich.table import Table
from rich.text import Text

from app.frontends.tui.grid import GridColumn, column_widths, text_grid
from app.frontends.tui.widgets import EpisodeTable, JointPanel, RigStatus

pytestmark = pytest.mark.batch

JOINT_ROWS = [("J1", "-2.618", "+0.350", "+0.350", "+0.340", "+2.618", "[······●····]"),
              ("gripper", "+0.0000", "+0.0294", "—", "+0.0294", "+0.0700", "[····●······]")]
RIG_ROWS = [("leader", "streaming", "200 Hz", "3 ms", "0", "AD-0042 fw 1.3"),
            ("front", "no frames", "0 Hz", "1.2 s", "timeouts 3, reconnects 1", "D435 123456")]
EPISODE_ROWS = [("1", "0", "00:13.7", "412", "63", "15.3%", "saved", "written", ""),
                ("3", "—", "00:12.4", "372", "—", "—", "recording", "—", "the follower lost its feedback for 0.3 s")]


def rich_table_lines(columns, rows, width: int) -> list[str]:
    """The plain lines of the Rich table the widgets drew before: no box, (0, 1) padding, expanded."""
    table = Table(box=None, expand=True, padding=(0, 1), header_style="dim")
    for c in columns:
        table.add_column(c.header, justify=c.justify, style=c.style, no_wrap=True,
                         **({"ratio": 1, "overflow": "ellipsis"} if c.flexible else {}))
    for row in rows:
        table.add_row(*row)
    console = Console(width=width, color_system=None, legacy_windows=False)
    return ["".join(seg.text for seg in line) for line in console.render_lines(table, console.options, pad=False)]


@pytest.mark.parametrize("columns, rows", [(JointPanel.columns, JOINT_ROWS), (RigStatus.columns, RIG_ROWS),
                                           (EpisodeTable.columns, EPISODE_ROWS)], ids=["joints", "rig", "episodes"])
@pytest.mark.parametrize("width", [76, 95, 120, 150])
def test_the_grid_lays_out_the_widgets_tables_as_rich_did(columns, rows, width):
    assert text_grid(columns, rows, width).plain.split("\n") == rich_table_lines(columns, rows, width)


def test_the_spare_width_goes_to_the_flexible_column_and_a_shortfall_is_cut_with_an_ellipsis():
    columns = (GridColumn("name"), GridColumn("note", flexible=True), GridColumn("n", "right"))
    rows = [("a", "a long note about it", "7")]
    natural = column_widths(columns, [[Text(c) for c in rows[0]]], None)
    assert natural == [4, 20, 1]  # each at its widest cell, header included
    assert column_widths(columns, [[Text(c) for c in rows[0]]], 40) == [4, 29, 1]  # 6 of padding
    narrow = text_grid(columns, rows, 20).plain.split("\n")
    assert narrow[1] == " a     a long n…  7 " and all(len(line) == 20 for line in narrow)


def test_without_a_flexible_column_the_spare_is_shared_and_without_a_width_nothing_is_added():
    columns = (GridColumn("a"), GridColumn("bbbb", "right"), GridColumn("c", "center"))
    rows = [("x", "1", "y")]
    assert text_grid(columns, rows).plain.split("\n") == [" a  bbbb  c ", " x     1  y "]
    wide = text_grid(columns, rows, 24).plain.split("\n")
    assert [len(line) for line in wide] == [24, 24]
    assert wide[1].split() == ["x", "1", "y"]


def test_cells_keep_their_styles_over_the_columns_and_the_header_is_dim():
    columns = (GridColumn("v", "right", style="dim"), GridColumn("state"))
    grid = text_grid(columns, [("1.0", Text("fault", style="bold red"))])
    spans = {(grid.plain[s.start:s.end], str(s.style)) for s in grid.spans}
    assert ("fault", "bold red") in spans and ("v", "dim") in spans and ("state", "dim") in spans
    assert ("1.0", "dim") in spans  # the column's style, under any of the cell's own
    with pytest.raises(ValueError, match="2 cells for 1 columns"):
        text_grid(columns[:1], [("a", "b")])
