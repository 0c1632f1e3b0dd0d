"""labelgen.rowfilter: the where-language parser, its exact evaluation (Arrow/SQL semantics) and the
soundness of row-group pruning from statistics (a group pruned never holds a matching row)."""

from __future__ import annotations

import math
import random

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from labelgen import rowfilter as rf

TYPES = {
    "abs_rel": pa.float64(),
    "frame_index": pa.int32(),
    "camera": pa.string(),
    "accepted": pa.bool_(),
    "error": pa.string(),
    "patterns": pa.list_(pa.string()),
}


def _table() -> pa.Table:
    return pa.table(
        {
            "abs_rel": pa.array([0.05, 0.2, None, float("nan"), 0.1], pa.float64()),
            "frame_index": pa.array([0, 1, 2, 3, 4], pa.int32()),
            "camera": ["CAM_FRONT", "CAM_BACK", "CAM_FRONT", None, "CAM_BACK"],
            "accepted": [True, False, None, True, False],
            "error": [None, None, "boom", None, None],
            "patterns": pa.array([[], ["a"], None, ["a", "b"], ["b"]], pa.list_(pa.string())),
        }
    )


def _rows(text: str) -> list[int]:
    return np.flatnonzero(rf.mask(rf.parse(text, TYPES), _table())).tolist()


@pytest.mark.parametrize(
    "text, rows",
    [
        ("abs_rel < 0.1", [0]),
        ("abs_rel <= 0.1", [0, 4]),
        ("0.1 > abs_rel", [0]),  # literal on the left flips the operator
        ("0.05 < abs_rel <= 0.2", [1, 4]),  # a chain
        ("abs_rel != 0.2", [0, 3, 4]),  # NaN != x is true; null is not
        ("not abs_rel < 0.1", [1, 3, 4]),  # NaN < x is false, so its negation is true; null stays null
        ("camera == 'CAM_FRONT' and frame_index >= 1", [2]),
        ('camera = "CAM_BACK" or frame_index == 0', [0, 1, 4]),
        ("camera in ('CAM_FRONT', 'CAM_X')", [0, 2]),
        ("camera not in ['CAM_FRONT']", [1, 4]),  # a null camera is neither in nor not in
        ("error is null and accepted", [0, 3]),
        ("error is not null", [2]),
        ("error == null", [0, 1, 3, 4]),
        ("not accepted", [1, 4]),
        ("'a' in patterns", [1, 3]),
        ("'b' not in patterns", [0, 1]),
        ("(frame_index < 2 or frame_index > 3) AND NOT camera == 'CAM_BACK'", [0]),
        ("frame_index in (1, 3)", [1, 3]),
        ("abs_rel < 1e-1", [0]),
        ("accepted == false", [1, 4]),
    ],
)
def test_where_strings_select_as_arrow_does(text, rows):
    assert _rows(text) == rows


@pytest.mark.parametrize(
    "text, message",
    [
        ("nope < 1", "'nope' is not a column; filterable columns: abs_rel, accepted"),
        ("abs_rel < 'x'", "abs_rel is double but 'x' is a string"),
        ("abs_rel <", "expected a column name or a value at position 9, found the end"),
        ("abs_rel < 0.1 and", "expected a column name or a value"),
        ("abs_rel < frame_index", "compares two columns"),
        ("1 < 2", "compares two values"),
        ("__import__('os').system('true')", "unexpected character '.'"),
        ("__import__ == 1", "'__import__' is not a column"),
        ("abs_rel < 0.1; camera", "unexpected character ';'"),
        ("abs_rel < 0.1 camera", "expected 'and', 'or' or the end"),
        ("camera", "expected a comparison"),
        ("frame_index in ()", "an empty list matches nothing"),
        ("frame_index in (1.5)", "not an integer"),
        ("patterns == 'a'", "a list column; test membership"),
        ("1 in patterns", "holds string values"),
        ("accepted < true", "compare it with == or !="),
        ("abs_rel < null", "use 'is null'"),
        ("", "an empty filter"),
        ("(abs_rel < 0.1", "expected ')'"),
    ],
)
def test_bad_where_strings_are_errors_naming_the_problem(text, message):
    with pytest.raises(rf.WhereError, match=_escape(message)):
        rf.parse(text, TYPES)


def _escape(s: str) -> str:
    import re

    return re.escape(s)


def _group_stats(table: pa.Table) -> callable:
    """Parquet-like statistics of a table: min/max over non-null, non-NaN values, null counts."""

    def stats(name: str) -> rf.ColumnStats | None:
        values = table.column(name).to_pylist()
        if pa.types.is_list(table.column(name).type):
            return rf.ColumnStats(len(values), sum(v is None for v in values))
        return rf.ColumnStats.of_values(values, floating=pa.types.is_floating(table.column(name).type))

    return stats


def _random_node(rng: random.Random, depth: int = 0) -> rf.Node:
    if depth < 2 and rng.random() < 0.45:
        kind = rng.choice(["and", "or", "not"])
        if kind == "not":
            return rf.Not(_random_node(rng, depth + 1))
        parts = tuple(_random_node(rng, depth + 1) for _ in range(rng.randint(2, 3)))
        return rf.And(parts) if kind == "and" else rf.Or(parts)
    column = rng.choice(["abs_rel", "frame_index", "camera", "accepted"])
    if rng.random() < 0.15:
        return rf.IsNull(column)
    value = {
        "abs_rel": lambda: rng.choice([0.0, 0.05, 0.1, 0.15, 0.3]),
        "frame_index": lambda: rng.randint(-1, 6),
        "camera": lambda: rng.choice(["A", "B", "C"]),
        "accepted": lambda: rng.random() < 0.5,
    }[column]
    if rng.random() < 0.2:
        return rf.IsIn(column, tuple({value() for _ in range(2)}))
    op = rng.choice(["==", "!="] if column == "accepted" else list(rf.OPS))
    return rf.Compare(column, op, value())


def _random_group(rng: random.Random) -> pa.Table:
    n = rng.randint(1, 4)

    def maybe(v):
        return None if rng.random() < 0.2 else v

    return pa.table(
        {
            "abs_rel": pa.array([maybe(rng.choice([0.05, 0.1, 0.15, float("nan")])) for _ in range(n)], pa.float64()),
            "frame_index": pa.array([maybe(rng.randint(0, 5)) for _ in range(n)], pa.int32()),
            "camera": pa.array([maybe(rng.choice(["A", "B"])) for _ in range(n)], pa.string()),
            "accepted": pa.array([maybe(rng.random() < 0.5) for _ in range(n)], pa.bool_()),
        }
    )


def test_pruning_never_drops_a_group_with_a_matching_row_and_does_prune():
    # Soundness over random filters (and/or/not, ranges, in, is null) and random groups with nulls
    # and NaN: a group the statistics rule out holds no row the exact evaluation keeps.
    rng = random.Random(7)
    pruned = 0
    for _ in range(3000):
        node, group = _random_node(rng), _random_group(rng)
        hits = rf.mask(node, group).any()
        if not rf.may_match(node, _group_stats(group)):
            pruned += 1
            assert not hits, (node, group.to_pylist())
    assert pruned > 300  # and pruning happens for a good share of them


def test_ranges_prune_from_min_max_and_unknown_statistics_keep_the_group():
    s = {"abs_rel": rf.ColumnStats(10, 0, 0.2, 0.4, True, floating=True)}
    node = rf.parse("abs_rel < 0.1", TYPES)
    assert not rf.may_match(node, s.get)
    assert rf.may_match(rf.parse("abs_rel < 0.3", TYPES), s.get)
    assert rf.may_match(rf.parse("not abs_rel < 0.1", TYPES), s.get)  # NaN rows may match
    ints = {"frame_index": rf.ColumnStats(10, 0, 1, 4, True)}  # no NaN in an int column
    assert not rf.may_match(rf.parse("not frame_index >= 0 or frame_index > 5", TYPES), ints.get)
    assert rf.may_match(rf.parse("not frame_index >= 2 or frame_index > 5", TYPES), ints.get)
    assert rf.may_match(node, {}.get)  # no statistics: keep
    all_null = {"abs_rel": rf.ColumnStats(10, 10)}
    assert not rf.may_match(node, all_null.get) and rf.may_match(rf.parse("abs_rel is null", TYPES), all_null.get)


def test_a_column_missing_from_a_table_reads_as_null():
    table = pa.table({"frame_index": pa.array([0, 1], pa.int32())})
    assert rf.mask(rf.parse("error is null", TYPES), table, TYPES).tolist() == [True, True]
    assert rf.mask(rf.parse("abs_rel < 1 or frame_index == 1", TYPES), table, TYPES).tolist() == [False, True]


def test_mask_agrees_with_arrow_expressions():
    table = _table()
    expr = (pc.field("abs_rel") < 0.15) & (pc.field("camera") == "CAM_FRONT")
    indexed = table.append_column("i", pa.array(range(table.num_rows)))
    assert indexed.filter(expr).column("i").to_pylist() == _rows("abs_rel < 0.15 and camera == 'CAM_FRONT'")
    assert math.isnan(table.column("abs_rel")[3].as_py())
