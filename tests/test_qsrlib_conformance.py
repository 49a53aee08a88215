"""QSRlib conformance: every reference vector in tests/data/qsrlib/ (QSRlib v0.4.1 outputs, see its README)."""

import argparse
import json
from pathlib import Path

import pytest

from qsr_kinematics.qsrlib import (
    compute,
    from_json,
    from_qsrlib_csv,
    load_trace,
    to_qsrlib_strings,
    to_records,
)
from qsr_kinematics.qsrlib.cli import register
from qsr_kinematics.qsrlib.reference import reference_strings

DATA = Path(__file__).parent / "data" / "qsrlib"

# The README's cases -> compute() parameters.
CASES = {
    "defaults": {},
    "q_factor_2p0": {"quantisation_factor": 2.0},
    "qsrs_for_global_namespace": {"pairs": [("o2", "o1")]},
    "qsrs_for_qsr_namespace": {"pairs": [("o1", "o2")]},
    "custom": {"quantisation_factor": 2.0, "pairs": [("o1", "o2")]},
    "validate_nocollapse": {"validate": True, "no_collapse": True},
    "validate_nonocollapse": {"validate": True, "no_collapse": False},
    "novalidate_nocollapse": {"validate": False, "no_collapse": True},
    "novalidate_nonocollapse": {"validate": False, "no_collapse": False},
}
DATA1_CALCULI = ("rcc5", "rcc8", "qtcbs", "qtccs")
# The README's collapsed chains of qtc.csv (q = 0.01, validate on, collapse on), for (human, robot).
QTC_CHAINS = {
    "qtcbs": "-,- | -,0 | 0,0 | 0,+ | +,+",
    "qtccs": "-,-,0,0 | -,-,+,0 | -,0,+,0 | -,0,+,+ | 0,0,+,+ | 0,0,+,0 | 0,+,+,0 | +,+,+,0 | +,+,0,0",
}


def _swap(state: str) -> str:
    """The (robot, human) state of a (human, robot) one: symbols 1<->2, 3<->4."""
    s = state.split(",")
    return ",".join([s[1], s[0], *([s[3], s[2]] if len(s) == 4 else [])])


def _data1_vectors():
    out = []
    for f in sorted(DATA.glob("data1_*.txt")):
        calc, case = f.stem[len("data1_"):].split("_", 1)
        out.append((f.name, calc, case))
    return out


def _check(got: list[str], expected: list[str], what: str) -> int:
    # Compared as a set (QSRlib's order is not part of its contract), with no duplicates on either side.
    assert len(got) == len(set(got)), f"{what}: duplicate lines"
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    assert not missing and not extra, f"{what}: missing {missing[:5]}, extra {extra[:5]}"
    assert len(got) == len(expected)
    return len(expected)


def test_data_files_are_complete():
    names = {p.name for p in DATA.iterdir()}
    assert {"LICENSE", "README.md", "data1.csv", "qtc.csv", "qtcbs_nocollapse.txt", "qtccs_nocollapse.txt"} <= names
    vectors = _data1_vectors()
    assert len(vectors) == 26
    # Every calculus the task names has every case the README lists for it.
    for calc in DATA1_CALCULI:
        cases = {case for _, c, case in vectors if c == calc}
        base = {"defaults", "q_factor_2p0", "qsrs_for_global_namespace", "qsrs_for_qsr_namespace"}
        extra = {"custom"} if calc.startswith("rcc") else {k for k in CASES if "validate" in k}
        assert cases == base | extra, calc


def test_every_qsrlib_vector_matches_exactly():
    data1 = from_qsrlib_csv(DATA / "data1.csv")
    qtc = from_qsrlib_csv(DATA / "qtc.csv")
    cases = lines = 0
    for fname, calc, case in _data1_vectors():
        assert calc in DATA1_CALCULI and case in CASES, fname
        expected = json.loads((DATA / fname).read_text())
        got = to_qsrlib_strings(compute(data1, calc, **CASES[case]))
        lines += _check(got, expected, fname)
        # The per-(frame, pair) loop reference agrees too, line for line.
        assert reference_strings(data1, calc, **CASES[case]) == got, fname
        cases += 1
    for calc in ("qtcbs", "qtccs"):
        fname = f"{calc}_nocollapse.txt"
        expected = [d[calc] for d in json.loads((DATA / fname).read_text())]
        res = compute(qtc, calc, quantisation_factor=0.01, validate=False, no_collapse=True,
                      pairs=[("human", "robot")])
        got = list(res.relation)
        assert len(got) == len(expected) == 363
        bad = [i for i, (a, b) in enumerate(zip(got, expected, strict=True)) if a != b]
        assert not bad, f"{fname}: {len(bad)} states differ, first at step {bad[:1]}"
        lines += len(expected)
        cases += 1
        for pair in (("human", "robot"), ("robot", "human")):
            chain = QTC_CHAINS[calc].split(" | ")
            expected = chain if pair[0] == "human" else [_swap(s) for s in chain]
            res = compute(qtc, calc, quantisation_factor=0.01, pairs=[pair])
            assert list(res.relation) == expected, (calc, pair)
            assert list(res.stamp) == [str(i) for i in range(1, len(expected) + 1)]
            lines += len(expected)
            cases += 1
    print(f"\nQSRlib conformance: {cases} cases, {lines} lines compared, 0 differences")
    assert cases == 26 + 2 + 4
    assert lines == 1642 + 2 * 363 + 2 * (5 + 9)  # 2396


def _cli(argv, capsys):
    parser = argparse.ArgumentParser(prog="qsrk")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    rc = args.func(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("fname", ["data1_rcc8_custom.txt", "data1_qtccs_defaults.txt",
                                   "data1_qtcbs_novalidate_nocollapse.txt", "data1_rcc5_qsrs_for_global_namespace.txt"])
def test_cli_on_csv_and_json_traces(fname, tmp_path, capsys):
    calc, case = fname[len("data1_"):-len(".txt")].split("_", 1)
    kw = CASES[case]
    argv = ["--calculus", calc]
    if "quantisation_factor" in kw:
        argv += ["--quantisation-factor", str(kw["quantisation_factor"])]
    if kw.get("validate") is False:
        argv.append("--no-validate")
    if kw.get("no_collapse"):
        argv.append("--no-collapse")
    if "pairs" in kw:
        argv += ["--pairs", ",".join(f"{a}:{b}" for a, b in kw["pairs"])]
    expected = set(json.loads((DATA / fname).read_text()))
    json_trace = tmp_path / "data1.json"
    json_trace.write_text(json.dumps(to_records(load_trace(DATA / "data1.csv"))))
    for trace in (DATA / "data1.csv", json_trace):
        rc, out, err = _cli(["qsrlib", str(trace), *argv], capsys)
        assert rc == 0, err
        assert set(json.loads(out)) == expected


def test_cli_argd_and_csv_format(tmp_path, capsys):
    rc, out, _ = _cli(["qsrlib", str(DATA / "data1.csv"), "--calculus", "argd", "--argd", "near=5,close=3,far=8",
                       "--pairs", "o1:o2"], capsys)
    assert rc == 0
    lines = json.loads(out)
    assert len(lines) == 49 and lines[0] == "1.0,o1,o2,{'argd': 'near'}"  # d(1) = sqrt(18) = 4.24
    rc, out, _ = _cli(["qsrlib", str(DATA / "data1.csv"), "--calculus", "rcc8", "--format", "csv"], capsys)
    assert rc == 0
    assert out.splitlines()[0] == "sequence,t,index,subject,object,rcc8"
    assert len(out.splitlines()) == 1 + 98


def test_json_trace_round_trip_and_3d_fields(tmp_path):
    tr = load_trace(DATA / "data1.csv")
    again = from_json(json.dumps(to_records(tr)))
    assert again.names == tr.names and (again.centres == tr.centres).all() and (again.sizes == tr.sizes).all()
    rec = {"1.0": {"a": {"x": 0, "y": 0, "z": 0, "xsize": 1, "ysize": 1, "zsize": 1},
                   "b": {"x": 0, "y": 0, "z": 5, "xsize": 1, "ysize": 1, "zsize": 1}}}
    three = from_json(json.dumps(rec))
    assert three.dim == 3
    # Same x-y footprint, 5 apart in z: disconnected only in 3-D.
    assert to_qsrlib_strings(compute(three, "rcc8", pairs=[("a", "b")])) == ["1.0,a,b,{'rcc8': 'dc'}"]
