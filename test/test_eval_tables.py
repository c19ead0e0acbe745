"""The paper's table layout: marks, average ranks and the CSV columns on hand-made numbers."""
import csv
import io
import math

from levstereo_core.evaluation.tables import Cell, _ranks, average_ranks, to_csv, to_markdown

REPS = ["histogram", "mdes"]
METHODS = ["baseline", "vsh", "bth"]


def _cells():
    values = {
        ("histogram", "baseline"): (40.0, 20.0, 3.0),
        ("histogram", "vsh"): (20.0, 10.0, 1.5),
        ("histogram", "bth"): (10.0, 5.0, 1.0),
        ("mdes", "baseline"): (30.0, 15.0, 2.0),
        ("mdes", "vsh"): (12.0, 6.0, 1.0),
        ("mdes", "bth"): (12.0, 7.0, 1.2),
    }
    return [Cell(r, m, dict(zip(("1PE", "2PE", "MAE"), v)), frames=5) for (r, m), v in values.items()]


def test_ranks_share_ties_and_put_nan_last():
    assert _ranks([3.0, 1.0, 2.0]) == [3.0, 1.0, 2.0]
    assert _ranks([1.0, 1.0, 2.0]) == [1.5, 1.5, 3.0]
    assert _ranks([math.nan, 1.0]) == [2.0, 1.0]


def test_average_rank_over_representations_and_metrics():
    ranks = average_ranks(_cells(), REPS, METHODS)
    # histogram: bth best on all 3 (rank 1), vsh 2, baseline 3.
    # mdes: 1PE tie vsh/bth (1.5 each), 2PE vsh 1 bth 2, MAE vsh 1 bth 2; baseline always 3.
    assert ranks["baseline"] == 3.0
    assert math.isclose(ranks["bth"], (1 + 1 + 1 + 1.5 + 2 + 2) / 6)
    assert math.isclose(ranks["vsh"], (2 + 2 + 2 + 1.5 + 1 + 1) / 6)


def test_markdown_marks_best_and_second_per_row():
    md = to_markdown(_cells(), REPS, METHODS)
    hist_row = next(l for l in md.splitlines() if l.startswith("| histogram"))
    cells = [c.strip() for c in hist_row.strip("|").split("|")]
    # columns: rep, baseline(1PE,2PE,MAE), vsh(...), bth(...)
    assert cells[1:4] == ["40.00", "20.00", "3.00"]
    assert cells[4:7] == ["_20.00_", "_10.00_", "_1.50_"]
    assert cells[7:10] == ["**10.00**", "**5.00**", "**1.00**"]
    mdes_row = next(l for l in md.splitlines() if l.startswith("| mdes"))
    mcells = [c.strip() for c in mdes_row.strip("|").split("|")]
    assert mcells[4] == mcells[7] == "**12.00**"  # tie: both best
    assert md.splitlines()[-1].startswith("| avg. rank")


def test_csv_has_one_row_per_cell_with_the_required_columns():
    rows = list(csv.DictReader(io.StringIO(to_csv(_cells()))))
    assert len(rows) == 6
    assert list(rows[0])[:5] == ["representation", "method", "1PE", "2PE", "MAE"]
    assert float(rows[2]["1PE"]) == 10.0 and rows[2]["method"] == "bth"
