"""The benchmark table printer: one table per op, only the columns its rows use."""

from mononerd.benchmarks import Row, format_table


def test_one_table_per_op_with_its_own_columns():
    rows = [Row("a", "c1", "forward", {"cpp": 1.5, "torch": 30.0}),
            Row("b", "c2", "time", {"auto": 2.0}, "s", "note b"),
            Row("a", "c1", "memory", {"cpp": 3.0}, "MB")]
    tables = format_table(rows).split("\n\n")
    assert len(tables) == 2
    a, b = (t.splitlines() for t in tables)
    assert a[0] == "| op | case | metric | unit | cpp | torch | note |"
    assert a[2] == "| a | c1 | forward | ms | 1.50 | 30.0 |  |"
    assert a[3] == "| a | c1 | memory | MB | 3.0 |  |  |"
    assert b[0] == "| op | case | metric | unit | auto | note |"
    assert b[2] == "| b | c2 | time | s | 2.00 | note b |"
