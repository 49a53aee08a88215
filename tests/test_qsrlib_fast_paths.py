"""The fast paths of `qsrk qsrlib` give exactly what the general paths give: the trace readers' column-wise
reading against the checked cell-by-cell one, the JSON output's join against json.dumps."""

import json

import numpy as np
import pytest

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.qsrlib import compute, from_qsrlib_csv, from_records, to_qsrlib_json, to_qsrlib_strings
from qsr_kinematics.qsrlib.trace import _stack_checked, _stack_regular

DATA1 = "tests/data/qsrlib/data1.csv"


def _both(records, dim):
    stamps = sorted(records, key=float)
    names = sorted({o for objs in records.values() for o in objs})
    frames = [records[t] for t in stamps]
    return _stack_regular(frames, names, dim), _stack_checked(frames, stamps, names, dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_regular_and_checked_paths_agree(dim):
    rng = np.random.default_rng(0)
    records = {f"{t}.5": {o: {"x": float(rng.normal()), "y": int(rng.integers(9)), "z": str(rng.normal()),
                              "xsize": 1.5, **({"ysize": "2"} if o == "b" else {})}
                          for o in ("b", "a", "c")} for t in range(7)}
    (c1, s1), (c2, s2) = _both(records, dim)
    assert np.array_equal(c1, c2) and np.array_equal(s1, s2)
    del records["3.5"]["a"]["z"]  # 2-D object in a 3-D trace: z = 0 on both paths
    (c1, s1), (c2, s2) = _both(records, dim)
    assert np.array_equal(c1, c2) and c1[3, 0, dim - 1] == (0.0 if dim == 3 else c1[3, 0, 1])


@pytest.mark.parametrize("cell, expect", [
    ({"x": 1.0, "y": 2.0, "xsize": float("nan")}, "zero size"),  # NaN size: a point, as in QSRlib
    ({"x": 1.0, "y": 2.0, "xsize": None}, "zero size"),
    ({"x": "one", "y": 2.0}, "x: expected a number for object 'a'"),
    ({"x": None, "y": 2.0}, "x: expected a number for object 'a'"),
    ({"y": 2.0}, "x: expected for object 'a'"),
    ({"x": float("nan"), "y": 2.0}, "x: expected a finite number for object 'a'"),
])
def test_irregular_cells_take_the_checked_path(cell, expect):
    records = {1.0: {"a": {"x": 0.0, "y": 0.0}, "b": {"x": 1.0, "y": 1.0}}, 2.0: {"a": cell, "b": {"x": 1, "y": 1}}}
    if expect == "zero size":
        tr = from_records(records)
        assert tr.sizes[1, 0, 0] == 0.0 and tr.centres[1, 0, 0] == 1.0
    else:
        with pytest.raises(QSRKError, match=expect):
            from_records(records)


def _records_of_csv(path):
    """The CSV read the way QSRlib's examples read it: one dict per row and object (the records route)."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    groups = {}
    for i, col in enumerate(header):
        prefix = col.rstrip("0123456789")
        role = {"o": "name", "agent": "name", "x": "x", "y": "y", "w": "xsize", "l": "ysize"}[prefix]
        groups.setdefault(col[len(prefix):], {})[role] = i
    return {float(j): {r[g["name"]]: {k: float(r[i]) for k, i in g.items() if k != "name"} for g in groups.values()}
            for j, r in enumerate(body, start=1)}


def test_dense_csv_equals_the_records_route(tmp_path):
    for path in (DATA1, "tests/data/qsrlib/qtc.csv"):
        dense, ref = from_qsrlib_csv(path), from_records(_records_of_csv(path))
        assert dense.names == ref.names and np.array_equal(dense.times, ref.times)
        assert np.array_equal(dense.centres, ref.centres) and np.array_equal(dense.sizes, ref.sizes)


def test_csv_that_is_not_dense_goes_through_records(tmp_path):
    p = tmp_path / "swap.csv"  # group 1 names a different object on row 2; an empty size cell is a point
    p.write_text("o1,x1,y1,w1,o2,x2,y2,w2\na,0,0,1,b,1,1,1\nb,5,5,,a,2,2,1\n\n")
    tr = from_qsrlib_csv(p)
    assert tr.names == ("a", "b") and tr.centres[1].tolist() == [[2.0, 2.0], [5.0, 5.0]]
    assert tr.sizes[1, :, 0].tolist() == [1.0, 0.0] and len(tr.times) == 2
    bad = tmp_path / "long.csv"
    bad.write_text("o1,x1,y1\na,0,0,7\n")
    with pytest.raises(QSRKError, match=r"line 2: expected 3 fields"):
        from_qsrlib_csv(bad)
    dup = tmp_path / "dup.csv"
    dup.write_text("o1,x1,y1,x1\na,0,0,0\n")
    with pytest.raises(QSRKError, match=r"column 'x1'.*already"):
        from_qsrlib_csv(dup)


@pytest.mark.parametrize("names", [("a", "b"), ('say "hi"', "b"), ("caf\u00e9", "b"), ("tab\there", "b"),
                                   ("back\\slash", "\x7f")])
@pytest.mark.parametrize("calculus", ["rcc8", "qtccs", "argd"])
def test_json_output_is_json_dumps(names, calculus):
    records = {float(t): {names[0]: {"x": 0.1 * t, "y": 0.0}, names[1]: {"x": 1.0, "y": 0.05 * t * t}}
               for t in range(6)}
    result = compute(from_records(records), calculus, argd={"near": 0.5, "far": 2.0})
    assert to_qsrlib_json(result) == json.dumps(to_qsrlib_strings(result))
