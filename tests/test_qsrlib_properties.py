"""Properties of the QSRlib-compatible calculi (hypothesis), and their bad-input errors."""

import argparse

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qsr_kinematics.calculi import QDC_LABELS, QTC27, RCC5
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.qsrlib import (
    RCC8_LABELS,
    RCC_TO_PROJECT,
    Trace,
    chains,
    compute,
    from_dataframe,
    from_json,
    from_qsrlib_csv,
    from_records,
    pair_indices,
    parse_argd,
    project_qdc_argd,
    qtc_pairs,
    rcc_pairs,
    to_project_labels,
    to_qsrlib_strings,
)
from qsr_kinematics.qsrlib.cli import parse_pairs, register
from qsr_kinematics.qsrlib.reference import reference_strings

SETTINGS = settings(max_examples=60, deadline=None)

# Grid values (exact ties: touching boxes, motion exactly q from a line) mixed with arbitrary floats.
coord = st.one_of(st.integers(-12, 12).map(lambda v: v / 2), st.floats(-10, 10, allow_nan=False))
extent = st.one_of(st.integers(0, 8).map(lambda v: v / 2), st.floats(0, 6, allow_nan=False))
qfactor = st.sampled_from([0.0, 0.5, 1.0, 2.0, 0.01])


@st.composite
def traces_2d(draw, min_frames=1, max_frames=6, grid=False):
    f = draw(st.integers(min_frames, max_frames))
    n = draw(st.integers(2, 3))
    c_st = st.integers(-12, 12).map(lambda v: v / 2) if grid else coord
    s_st = st.integers(0, 8).map(lambda v: v / 2) if grid else extent
    c = np.array(draw(st.lists(c_st, min_size=f * n * 2, max_size=f * n * 2))).reshape(f, n, 2)
    s = np.array(draw(st.lists(s_st, min_size=f * n * 2, max_size=f * n * 2))).reshape(f, n, 2)
    return Trace(np.arange(1.0, f + 1), tuple(f"o{i + 1}" for i in range(n)), c, s)


def lift(tr: Trace, z: float, zsize: float, z_per_object=None) -> Trace:
    """The 3-D trace with every object at height z (or z_per_object) and z-extent zsize."""
    f, n, _ = tr.centres.shape
    zc = np.full((f, n, 1), z) if z_per_object is None else np.broadcast_to(np.asarray(z_per_object), (f, n))[..., None]
    return Trace(tr.times, tr.names, np.concatenate([tr.centres, zc], -1),
                 np.concatenate([tr.sizes, np.full((f, n, 1), zsize)], -1))


def _options():
    return st.fixed_dictionaries({"validate": st.booleans(), "no_collapse": st.booleans()})


# ---------------------------------------------------------------- 3-D reduces to 2-D


@SETTINGS
@given(traces_2d(), st.floats(-5, 5, allow_nan=False), st.floats(0.5, 4), qfactor)
def test_rcc_3d_reduces_to_2d(tr, z, zsize, q):
    pairs = pair_indices(tr.names)
    two = rcc_pairs(tr.centres, tr.sizes, pairs, q)
    three = rcc_pairs(lift(tr, z, zsize).centres, lift(tr, z, zsize).sizes, pairs, q)
    # Prisms over the 2-D boxes with the same z-extent share their top and bottom faces, so a non-tangential
    # proper part in 2-D is a tangential one in 3-D; every other RCC-8 relation is unchanged.
    lab = np.array(RCC8_LABELS)
    expected = np.where(lab[two] == "ntpp", "tpp", np.where(lab[two] == "ntppi", "tppi", lab[two]))
    assert (lab[three] == expected).all()
    for calc in ("rcc5", "rcc4", "rcc2"):
        a = compute(tr, calc, quantisation_factor=q).relation
        b = compute(lift(tr, z, zsize), calc, quantisation_factor=q).relation
        assert list(a) == list(b)


@SETTINGS
@given(traces_2d(), st.floats(-5, 5, allow_nan=False), qfactor,
       st.sampled_from(["rcc8", "rcc5", "rcc4", "rcc2"]))
def test_rcc_2d_data_in_a_3d_trace_is_2d(tr, z, q, calc):
    # 2-D boxes embedded at one height with no z-extent (z, zsize columns filled with a constant and 0):
    # the flat z-axis is ignored and every relation, ntpp included, is QSRlib's 2-D one.
    assert list(compute(tr, calc, q).relation) == list(compute(lift(tr, z, 0.0), calc, q).relation)


@SETTINGS
@given(traces_2d(min_frames=2), st.floats(-5, 5, allow_nan=False), qfactor, _options())
def test_qtc_3d_reduces_to_2d(tr, z, q, opts):
    pairs = pair_indices(tr.names)
    three = lift(tr, z, 1.0)
    assert (qtc_pairs(tr.centres, pairs, q) == qtc_pairs(three.centres, pairs, q)).all()
    for calc in ("qtcbs", "qtccs"):
        assert to_qsrlib_strings(compute(tr, calc, q, **opts)) == to_qsrlib_strings(compute(three, calc, q, **opts))


@SETTINGS
@given(traces_2d(), st.floats(-5, 5, allow_nan=False))
def test_argd_3d_reduces_to_2d(tr, z):
    thr = {"touch": 0.5, "close": 2.0, "near": 5.0, "far": 9.0}
    assert list(compute(tr, "argd", argd=thr).relation) == list(compute(lift(tr, z, 1.0), "argd", argd=thr).relation)


def test_3d_sees_height():
    # Two objects stacked vertically: the same 2-D footprint, apart or approaching only along z.
    c = np.array([[[0, 0, 0], [0, 0, 4]], [[0, 0, 1], [0, 0, 4]]], dtype=float)
    tr = Trace(np.array([0.0, 1.0]), ("cup", "shelf"), c, np.ones_like(c))
    assert compute(tr, "rcc8", pairs=[("cup", "shelf")]).relation[0] == "dc"
    assert list(compute(tr, "qtcbs", validate=False, no_collapse=True).relation) == ["-,0", "0,-"]
    # In 2-D (z dropped) they are equal boxes and nothing moves.
    flat = Trace(tr.times, tr.names, c[..., :2], np.ones_like(c[..., :2]))
    assert compute(flat, "rcc8", pairs=[("cup", "shelf")]).relation[0] == "eq"


# ---------------------------------------------------------------- vectorised == per-(frame, pair) loop


@SETTINGS
@given(traces_2d(min_frames=2), st.booleans(), st.floats(-3, 3), st.sampled_from([0.0, 1.5]), qfactor,
       _options(), st.sampled_from(["rcc2", "rcc4", "rcc5", "rcc8", "qtcbs", "qtccs", "argd"]))
def test_vectorised_equals_loop_reference(tr, three_d, z0, zsize, q, opts, calc):
    if three_d:
        tr = lift(tr, 0.0, zsize, z_per_object=z0 * np.arange(len(tr.names)))
    kw = dict(quantisation_factor=q, argd={"a": 1.0, "b": 3.0, "c": 6.0}, **opts)
    assert to_qsrlib_strings(compute(tr, calc, **kw)) == reference_strings(tr, calc, **kw)


# ---------------------------------------------------------------- structure of the relations


@SETTINGS
@given(traces_2d(grid=True), st.sampled_from([0.0, 0.5, 1.0]))
def test_rcc8_converse_on_exact_grid(tr, q):
    # On a half-integer grid all arithmetic is exact, so swapping the boxes gives the converse relation.
    pairs = pair_indices(tr.names)
    conv = np.array([0, 1, 2, 3, 6, 7, 4, 5])  # dc ec po eq tpp ntpp tppi ntppi -> converse
    assert (conv[rcc_pairs(tr.centres, tr.sizes, pairs, q)] == rcc_pairs(tr.centres, tr.sizes, pairs[:, ::-1], q)).all()


@SETTINGS
@given(traces_2d(min_frames=2, grid=True), st.sampled_from([0.0, 0.5]))
def test_qtc_swap_on_exact_grid(tr, q):
    pairs = pair_indices(tr.names)
    a = qtc_pairs(tr.centres, pairs, q)
    b = qtc_pairs(tr.centres, pairs[:, ::-1], q)
    assert (a[..., [1, 0, 3, 2]] == b).all()


@SETTINGS
@given(st.lists(st.lists(st.integers(-1, 1), min_size=4, max_size=4), min_size=1, max_size=12),
       st.sampled_from([2, 4]))
def test_validated_chains_are_legal(states, ncol):
    sym = np.array(states, dtype=np.int8)[:, None, :ncol]
    collapsed = chains(sym, validate=False)
    valid = chains(sym, validate=True)
    # Dropping the inserted states gives back the collapsed chain, without consecutive repeats.
    assert (valid.states[valid.step >= 0] == collapsed.states).all()
    assert not any((collapsed.states[1:] == collapsed.states[:-1]).all(-1))
    assert (valid.seq == np.arange(1, len(valid.seq) + 1)).all()
    for p, c in zip(valid.states[:-1].astype(int), valid.states[1:].astype(int), strict=True):
        assert np.abs(p - c).max() <= 1  # no jump between - and +
        for j1 in range(ncol - 1):
            for j2 in range(j1 + 1, ncol):
                # CND: one moving symbol cannot hand over to another one in a single step.
                one_each = abs(p[j1]) + abs(p[j2]) == 1 and abs(c[j1]) + abs(c[j2]) == 1
                assert not (one_each and (p[[j1, j2]] != c[[j1, j2]]).any())


def test_mapping_to_project_labels():
    tr = from_qsrlib_csv("tests/data/qsrlib/data1.csv")
    for calc, m in RCC_TO_PROJECT.items():
        assert set(m.values()) <= set(RCC5)
        df = to_project_labels(compute(tr, calc))
        assert list(df.columns) == ["sequence", "t", "subject", "object", "rcc"]
    r8, r5 = to_project_labels(compute(tr, "rcc8")), to_project_labels(compute(tr, "rcc5"))
    assert (r8["rcc"] == r5["rcc"]).all()
    q = to_project_labels(compute(tr, "qtccs", validate=False, no_collapse=True))
    assert set(q["qtc"]) <= set(QTC27) and len(q) == 96
    b = to_project_labels(compute(tr, "qtcbs", validate=False, no_collapse=True))
    assert (b["qtc"] == q["qtc"]).all()  # q1, q2 are QTC_B's two symbols, in QTC_C too
    d = to_project_labels(compute(tr, "argd", argd=project_qdc_argd()))
    assert set(d["qdc"]) <= set(QDC_LABELS)
    with pytest.raises(QSRKError, match="frame-aligned"):
        to_project_labels(compute(tr, "qtcbs"))
    with pytest.raises(QSRKError, match="rcc4"):
        to_project_labels(compute(tr, "rcc4"))
    with pytest.raises(QSRKError, match="argd labels"):
        to_project_labels(compute(tr, "argd", argd={"near": 3.0}))


def test_dataframe_input_matches_csv_input():
    tr = from_qsrlib_csv("tests/data/qsrlib/data1.csv")
    rows = [{"frame": f + 1, "object": n, "x": tr.centres[f, o, 0], "y": tr.centres[f, o, 1],
             "xsize": tr.sizes[f, o, 0], "ysize": tr.sizes[f, o, 1]}
            for f in range(len(tr.times)) for o, n in enumerate(tr.names)]
    df_tr = from_dataframe(pd.DataFrame(rows).sample(frac=1.0, random_state=0))
    for calc in ("rcc8", "qtccs"):
        assert to_qsrlib_strings(compute(df_tr, calc)) == to_qsrlib_strings(compute(tr, calc))


# ---------------------------------------------------------------- bad input


def _obj(x=0.0, y=0.0, **kw):
    return {"x": x, "y": y, **kw}


def test_missing_object_names_object_and_time(tmp_path):
    with pytest.raises(QSRKError, match=r"object 'b'.*missing at t=2\.0"):
        from_records({1.0: {"a": _obj(), "b": _obj()}, 2.0: {"a": _obj()}})
    df = pd.DataFrame({"t": [0.0, 0.0, 0.5], "object": ["a", "b", "a"], "x": [0, 1, 2], "y": [0, 0, 0]})
    with pytest.raises(QSRKError, match=r"object 'b'.*missing at t=0\.5"):
        from_dataframe(df)
    p = tmp_path / "gap.csv"
    p.write_text("o1,x1,y1,o2,x2,y2\na,0,0,b,1,1\na,0,1,,,\n")
    with pytest.raises(QSRKError, match=r"object 'b'.*missing at t=2\.0"):
        from_qsrlib_csv(p)


def test_negative_box_size():
    with pytest.raises(QSRKError, match=r"ysize: expected a box size >= 0 for object 'b' at t=1\.0, got -2\.0"):
        from_records({1.0: {"a": _obj(xsize=1, ysize=1), "b": _obj(xsize=1, ysize=-2)}})
    df = pd.DataFrame({"frame": [1, 1], "object": ["a", "b"], "x": [0, 1], "y": [0, 0], "z": [0, 0],
                       "xsize": [1, 1], "ysize": [1, 1], "zsize": [1, -0.5]})
    with pytest.raises(QSRKError, match=r"zsize: expected a box size >= 0 for object 'b'"):
        from_dataframe(df)


def test_qtc_needs_two_frames():
    tr = from_records({1.0: {"a": _obj(), "b": _obj(1.0)}})
    with pytest.raises(QSRKError, match=r"frames: expected at least 2 frames for QTC, got 1"):
        compute(tr, "qtcbs")
    assert len(compute(tr, "rcc8")) == 2  # single-frame calculi are fine


def test_unknown_calculus_and_bad_parameters():
    tr = from_records({1.0: {"a": _obj(), "b": _obj(1.0)}, 2.0: {"a": _obj(), "b": _obj(2.0)}})
    with pytest.raises(QSRKError, match=r"calculus: expected one of .*got 'rcc9'"):
        compute(tr, "rcc9")
    with pytest.raises(QSRKError, match=r"quantisation_factor: expected a number >= 0, got -1"):
        compute(tr, "rcc8", quantisation_factor=-1)
    with pytest.raises(QSRKError, match=r"argd: expected thresholds"):
        compute(tr, "argd")
    with pytest.raises(QSRKError, match=r"pairs: object 'c' is not in the trace"):
        compute(tr, "rcc8", pairs=[("a", "c")])
    with pytest.raises(QSRKError, match=r"pairs: expected two different objects"):
        compute(tr, "rcc8", pairs=[("a", "a")])
    with pytest.raises(QSRKError, match=r"times: expected strictly increasing"):
        Trace(np.array([1.0, 1.0]), ("a", "b"), np.zeros((2, 2, 2)), np.zeros((2, 2, 2)))
    with pytest.raises(QSRKError, match=r"x: expected a finite number for object 'a'"):
        from_records({1.0: {"a": _obj(x=float("nan")), "b": _obj()}})
    with pytest.raises(QSRKError, match=r"trace: expected JSON"):
        from_json("{not json")


@pytest.mark.parametrize("spec", ["a-b", "a:", ":b", "a:b:c", "a:b,", "a:b,c"])
def test_malformed_pairs(spec):
    with pytest.raises(QSRKError, match=r"--pairs: expected subject:object"):
        parse_pairs(spec)


@pytest.mark.parametrize("spec, message", [("close", "expected label=threshold"), ("close=", "expected label="),
                                           ("=3", "expected label="), ("close=x", "threshold of 'close'"),
                                           ("close=1,close=2", "given twice"), ("close=nan", "expected a number")])
def test_malformed_argd(spec, message):
    with pytest.raises(QSRKError, match=message):
        parse_argd(spec)


def test_cli_errors(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="qsrk")
    register(parser.add_subparsers(dest="command", required=True))
    data1 = "tests/data/qsrlib/data1.csv"
    bad = [
        ([data1, "--calculus", "qtc"], "--calculus: expected one of rcc2|rcc4|rcc5|rcc8|qtcbs|qtccs|argd, got 'qtc'"),
        ([data1, "--calculus", "rcc8", "--pairs", "o1-o2"], "--pairs: expected subject:object"),
        ([data1, "--calculus", "argd", "--argd", "close:10"], "--argd: expected label=threshold"),
        ([data1, "--calculus", "argd"], "--argd: expected label=threshold"),
        ([str(tmp_path / "none.json"), "--calculus", "rcc8"], "no such file"),
    ]
    for argv, message in bad:
        args = parser.parse_args(["qsrlib", *argv])
        assert args.func(args) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
