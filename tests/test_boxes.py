"""Box tracks (perception.boxes, qsrk boxes): the geometry against hand computations and brute force, the rates
against the core's convention, missing boxes, labels, metres from depth, and the command."""

import itertools
import json

import cv2
import numpy as np
import pandas as pd
import pytest

from perception.boxes import (
    box_coverage,
    box_depth,
    box_tracks,
    check_boxes,
    rectangle_gap,
)
from perception.camera import CameraModel
from perception.metrics import RateOptions, pair_rates
from qsr_kinematics.calculi import centre_rates
from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError

A = (0, 0, 10, 10)


@pytest.mark.parametrize("b,gap,signed,cover_a,cover_b", [
    ((10, 0, 20, 10), 0.0, 0.0, 0.0, 0.0),          # touching along an edge
    ((10, 10, 20, 20), 0.0, 0.0, 0.0, 0.0),         # touching at a corner
    ((2, 3, 4, 5), 0.0, -4.0, 0.04, 1.0),           # nested: shift b left by 4 to separate (right 8, up 5, down 7)
    ((13, 14, 20, 20), 5.0, 5.0, 0.0, 0.0),         # disjoint diagonally: hypot(3, 4)
    ((0, 12, 10, 20), 2.0, 2.0, 0.0, 0.0),          # disjoint below
    ((5, 5, 15, 15), 0.0, -5.0, 0.25, 0.25),        # partial overlap, 5 x 5 shared
    ((0, 0, 10, 10), 0.0, -10.0, 1.0, 1.0),         # identical
])
def test_rectangle_gap_and_coverage_by_hand(b, gap, signed, cover_a, cover_b):
    assert rectangle_gap(A, b) == pytest.approx(gap)
    assert rectangle_gap(b, A) == pytest.approx(gap)
    assert rectangle_gap(A, b, signed=True) == pytest.approx(signed)
    assert box_coverage(A, b) == pytest.approx(cover_a) and box_coverage(b, A) == pytest.approx(cover_b)


def test_zero_area_box_has_no_coverage():
    assert np.isnan(box_coverage((3, 3, 3, 8), A)) and box_coverage(A, (3, 3, 3, 8)) == 0.0


def test_gap_and_coverage_equal_brute_force_on_integer_boxes():
    # integer corners: the closest points lie on the integer lattice, and the cells of a box are unit squares
    rng = np.random.default_rng(0)
    for _ in range(60):
        a, b = (np.sort(rng.integers(0, 12, size=(2, 2)), axis=0).T.reshape(-1)[[0, 2, 1, 3]] for _ in range(2))
        if a[2] == a[0] or a[3] == a[1] or b[2] == b[0] or b[3] == b[1]:
            continue
        pa = np.array(list(itertools.product(range(a[0], a[2] + 1), range(a[1], a[3] + 1))), float)
        pb = np.array(list(itertools.product(range(b[0], b[2] + 1), range(b[1], b[3] + 1))), float)
        brute = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
        assert rectangle_gap(a, b) == pytest.approx(brute)
        cells_a = {(x, y) for x in range(a[0], a[2]) for y in range(a[1], a[3])}
        cells_b = {(x, y) for x in range(b[0], b[2]) for y in range(b[1], b[3])}
        assert box_coverage(a, b) == pytest.approx(len(cells_a & cells_b) / len(cells_a))


def boxes_table(rng=None, T=7):
    """Two objects a, b moving over T frames at irregular times; c appears only at frame T (neither a nor b)."""
    rng = rng or np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.05, 0.2, T))
    rows = []
    for k in range(T):
        for name in ("a", "b"):
            x, y = rng.uniform(0, 100, 2)
            w, h = rng.uniform(5, 30, 2)
            rows.append({"sequence": "s1", "frame": k, "t": t[k], "object": name, "x1": x, "y1": y, "x2": x + w,
                         "y2": y + h})
    rows.append({"sequence": "s1", "frame": T, "t": t[-1] + 0.1, "object": "c", "x1": 0, "y1": 0, "x2": 1, "y2": 1})
    return pd.DataFrame(rows)


def pair_rows(df, s="a", o="b"):
    return df[(df["subject"] == s) & (df["object"] == o)].reset_index(drop=True)


@pytest.mark.parametrize("rates", [RateOptions(), RateOptions("difference", 2), RateOptions("savgol", 4, 2)])
def test_rates_follow_the_core_convention_on_the_centres(rates):
    boxes = boxes_table()
    out = pair_rows(box_tracks(boxes, pairs=[("a", "b")], rates=rates))
    ab = boxes[boxes["object"] != "c"]
    c1 = ab[ab["object"] == "a"][["x1", "y1", "x2", "y2"]].to_numpy()
    c2 = ab[ab["object"] == "b"][["x1", "y1", "x2", "y2"]].to_numpy()
    c1 = np.stack([(c1[:, 0] + c1[:, 2]) / 2, (c1[:, 1] + c1[:, 3]) / 2], 1)
    c2 = np.stack([(c2[:, 0] + c2[:, 2]) / 2, (c2[:, 1] + c2[:, 3]) / 2], 1)
    t = ab["t"].unique()
    expected = (centre_rates(t, c1, c2, rates.window) if rates.method == "difference"
                else pair_rates(t, c1, c2, rates))
    assert len(out) == len(t)  # frame 7 holds only c: no row for (a, b)
    np.testing.assert_allclose(out[["m2", "m3", "m4", "m5"]].to_numpy(), expected, rtol=1e-12, atol=1e-9)
    first = rates.window if rates.method == "difference" else rates.window - 1  # steps before a rate exists
    assert np.isnan(expected[:first, 1]).all() and np.isfinite(expected[first:, 1]).all()


def test_every_ordered_pair_by_default_and_its_rows():
    df = box_tracks(boxes_table())
    assert set(zip(df["subject"], df["object"], strict=True)) == set(itertools.permutations("abc", 2))
    assert list(df.columns[:12]) == ["sequence", "frame", "t", "subject", "object", *(f"m{i}" for i in range(1, 8))]
    # a pair has a row wherever one of its objects has a box: (a, c) at frames 0..7, every metric NaN
    ac = pair_rows(df, "a", "c")
    assert list(ac["frame"]) == list(range(8)) and ac[[f"m{i}" for i in range(1, 8)]].isna().all().all()
    ab, ba = pair_rows(df), pair_rows(df, "b", "a")
    np.testing.assert_allclose(ab[["m1", "m2", "m3"]], ba[["m1", "m2", "m3"]])
    np.testing.assert_allclose(ab[["m4", "m5", "m6", "m7"]].to_numpy(), ba[["m5", "m4", "m7", "m6"]].to_numpy())


def test_missing_box_gives_nan_and_breaks_the_rates():
    boxes = boxes_table()
    boxes = boxes[~((boxes["object"] == "b") & (boxes["frame"] == 3))]
    ab = pair_rows(box_tracks(boxes, pairs=[("a", "b")]))
    assert list(ab["frame"]) == list(range(7))
    metrics = [f"m{i}" for i in range(1, 8)]
    assert ab.loc[3, metrics].isna().all()
    assert ab.loc[4, ["m3", "m4", "m5"]].isna().all() and ab.loc[4, ["m1", "m2", "m6", "m7"]].notna().all()
    assert ab.loc[5, metrics].notna().all()


def test_pairs_naming_an_object_without_boxes_is_refused():
    with pytest.raises(QSRKError, match=r"pairs: object\(s\) \['cup'\] have no box"):
        box_tracks(boxes_table(), pairs=[("a", "cup")])


@pytest.mark.parametrize("mutate,message", [
    (lambda d: d.drop(columns="y2"), "missing column 'y2'"),
    (lambda d: d.assign(x2=np.where(d.index == 4, d["x1"] - 1, d["x2"])), r"column 'x2', row 5: expected x2 >= x1"),
    (lambda d: pd.concat([d, d.iloc[[2]]], ignore_index=True), r"row 16: duplicate box for \(sequence, frame, "
                                                               r"object\) = \(s1, 1, a\)"),
    (lambda d: d.assign(t=np.where(d["frame"] == 3, 0.0, d["t"])), r"column 't', row 7: expected t strictly "
                                                                   r"increasing with the frame"),
    (lambda d: d.assign(t=np.where(d.index == 3, 9.0, d["t"])), r"column 't', row 4: expected one time per frame"),
    (lambda d: d.assign(frame=np.where(d.index == 0, 0.5, d["frame"])), r"column 'frame', row 1: expected a whole"),
    (lambda d: d.assign(y1=np.where(d.index == 2, np.nan, d["y1"])), r"column 'y1', row 3: expected a finite"),
    (lambda d: d.iloc[:0], "expected at least one box"),
])
def test_bad_boxes_name_column_row_and_value(mutate, message):
    with pytest.raises(QSRKError, match=message):
        check_boxes(mutate(boxes_table()))


def test_labels_join_and_unknown_keys():
    boxes = boxes_table()
    labels = pd.DataFrame({"sequence": "s1", "frame": [0, 1], "subject": "a", "object": "b", "rcc": ["DC", "PO"],
                           "qtc": ["", "-"]})
    ab = pair_rows(box_tracks(boxes, labels=labels))
    assert list(ab["rcc"]) == ["DC", "PO"] + [""] * 5 and list(ab["qtc"]) == ["", "-"] + [""] * 5
    bad = pd.concat([labels, labels.iloc[[0]].assign(frame=42)], ignore_index=True)
    with pytest.raises(QSRKError, match=r"1 of 3 label rows match no track row, e.g. row 3: \(s1, 42, a, b\)"):
        box_tracks(boxes, labels=bad)
    with pytest.warns(UserWarning, match="1 of 3 label rows match no track row"):
        out = box_tracks(boxes, labels=bad, unknown_labels="drop")
    assert list(pair_rows(out)["rcc"][:2]) == ["DC", "PO"]
    with pytest.raises(QSRKError, match="duplicate label row"):
        box_tracks(boxes, labels=pd.concat([labels, labels.iloc[[1]]]))
    with pytest.raises(QSRKError, match=r"label column\(s\) \['m1'\] clash"):
        box_tracks(boxes, labels=labels.assign(m1="x"))


CAMERA = CameraModel(fx=100.0, fy=200.0, cx=50.0, cy=40.0, depth_scale=1000.0)


def test_box_depth_is_the_median_of_valid_pixels():
    d = np.zeros((10, 10))
    d[2:4, 1:4] = [[1.0, 2.0, 0.0], [3.0, np.nan, 5.0]]
    assert box_depth(np.array([1.0, 2.0, 4.0, 4.0]), d) == 2.5     # columns 1..3, rows 2..3: valid 1, 2, 3, 5
    assert box_depth(np.array([1.2, 2.5, 3.1, 3.9]), d) == 2.5     # fractional corners: the same pixels
    assert np.isnan(box_depth(np.array([6.0, 6.0, 9.0, 9.0]), d))  # no reading


def test_metres_from_depth_match_a_hand_computation(tmp_path):
    # frame 0: a at depth 2 m, b at 3 m (with holes and one far outlier that the median ignores); frame 1: b moved
    boxes = pd.DataFrame({"sequence": "s1", "frame": [0, 0, 1, 1], "t": [0.0, 0.0, 0.5, 0.5],
                          "object": ["a", "b", "a", "b"], "x1": [10, 40, 10, 50], "y1": [10, 20, 10, 20],
                          "x2": [20, 60, 20, 70], "y2": [30, 40, 30, 40]})
    (tmp_path / "depth" / "s1").mkdir(parents=True)
    for k, bx in enumerate([40, 50]):
        depth = np.zeros((80, 100), np.uint16)
        depth[10:30, 10:20] = 2000
        depth[20:40, bx:bx + 20] = 3000
        depth[20, bx] = 0
        depth[21, bx] = 60000
        cv2.imwrite(str(tmp_path / "depth" / "s1" / f"{k:06d}.png"), depth)
    out = pair_rows(box_tracks(boxes, pairs=[("a", "b")], camera=CAMERA, depth_dir=tmp_path / "depth"))

    def point(u, v, z):
        return np.array([(u - 50) * z / 100, (v - 40) * z / 200, z])

    pa = point(15, 20, 2.0)
    pb = [point(50, 30, 3.0), point(60, 30, 3.0)]
    m2 = [np.linalg.norm(pa - p) for p in pb]
    # gaps: frame 0 x 40 - 20 = 20 px, y 20 - 30 < 0; frame 1 x 30 px; at z = 2.5 m: 20 * 2.5 / 100 m
    np.testing.assert_allclose(out["m1"], [20 * 2.5 / 100, 30 * 2.5 / 100])
    np.testing.assert_allclose(out["m2"], m2)
    assert out["m3"][1] == pytest.approx((m2[1] - m2[0]) / 0.5)
    assert out["m4"][1] == pytest.approx((np.linalg.norm(pa - pb[1]) - m2[0]) / 0.5)  # a held
    assert out["m5"][1] == pytest.approx((np.linalg.norm(pa - pb[0]) - m2[0]) / 0.5)  # b held: a did not move
    np.testing.assert_allclose(out[["m6", "m7"]], 0.0)
    with pytest.raises(QSRKError, match="give both"):
        box_tracks(boxes, camera=CAMERA)
    (tmp_path / "depth" / "s1" / "000001.png").unlink()
    with pytest.raises(QSRKError, match="expected a depth image for frame 1"):
        box_tracks(boxes, camera=CAMERA, depth_dir=tmp_path / "depth")


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_round_trip_labels_metres_and_refusals(tmp_path, capsys):
    boxes = boxes_table()
    boxes.to_csv(tmp_path / "boxes.csv", index=False)
    labels = pd.DataFrame({"sequence": "s1", "frame": [0, 1], "subject": "a", "object": "b", "qtc": ["0", "NA"]})
    labels.to_csv(tmp_path / "labels.csv", index=False)
    (tmp_path / "pairs.json").write_text(json.dumps({"pairs": [["a", "b"], ["b", "a"]]}))
    code, out, err = run(capsys, "boxes", tmp_path / "boxes.csv", "--out", tmp_path / "tracks.parquet", "--pairs",
                         tmp_path / "pairs.json", "--labels", tmp_path / "labels.csv", "--rate-window", 2)
    assert code == 0, err
    assert json.loads(out)["rows"] == 14 and json.loads(out)["units"] == "pixels"
    got = pd.read_parquet(tmp_path / "tracks.parquet")
    want = box_tracks(boxes, pairs=[("a", "b"), ("b", "a")], rates=RateOptions("difference", 2),
                      labels=labels.astype({"qtc": str}))
    pd.testing.assert_frame_equal(got, want)
    assert list(pair_rows(got)["qtc"][:2]) == ["0", "NA"]  # label text kept as written
    before = (tmp_path / "boxes.csv").read_bytes()
    for target, flag in ((tmp_path / "boxes.csv", "BOXES"), (tmp_path / "labels.csv", "--labels")):
        code, _, err = run(capsys, "boxes", tmp_path / "boxes.csv", "--out", target, "--labels",
                           tmp_path / "labels.csv")
        assert code == 2 and f"which is the input {flag}" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "boxes.csv").read_bytes() == before
    code, _, err = run(capsys, "boxes", tmp_path / "boxes.csv", "--out", tmp_path / "t.csv", "--camera",
                       tmp_path / "camera.json")
    assert code == 2 and "give both" in err and not (tmp_path / "t.csv").exists()
