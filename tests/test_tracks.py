import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.calculi import RCC5
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import read_tracks, tracks_to_batch, validate_tracks, write_tracks


def table():
    return pd.DataFrame({
        "sequence": ["v1"] * 3 + ["v2"] * 2, "t": [0.0, 0.25, 0.5, 0.0, 0.25],
        "subject": ["hand"] * 5, "object": ["bottle"] * 5,
        "m1": [0.3, 0.1, 0.0, 1.0, np.nan], "m2": [1.0, 0.8, 0.7, 2.0, 2.1], "m3": [np.nan, -0.8, -0.4, np.nan, 0.4],
        "m4": [np.nan, 0.0, 0.0, np.nan, 0.0], "m5": [np.nan, -0.8, -0.4, np.nan, 0.4],
        "rcc": ["DC", "DC", "PO", "", None],
    })


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip(tmp_path, suffix):
    df = table()
    write_tracks(df, tmp_path / f"t{suffix}")
    back = read_tracks(tmp_path / f"t{suffix}")
    np.testing.assert_allclose(back[["m1", "m2", "m3"]].to_numpy(float), df[["m1", "m2", "m3"]].to_numpy(float))
    assert list(back["sequence"]) == list(df["sequence"])


def test_batch_padding_and_labels():
    b = tracks_to_batch(table(), label_sets={"rcc": RCC5})
    assert b.metrics.shape == (2, 3, 5) and list(b.lengths) == [3, 2]
    assert np.isnan(b.metrics[1, 2]).all() and b.rows[1, 2] == -1
    assert b.labels[0, :, 0].tolist() == [0, 0, 1] and b.labels[1, :, 0].tolist() == [-1, -1, -1]
    assert list(b.keys["sequence"]) == ["v1", "v2"]


@pytest.mark.parametrize("mutate,message", [
    (lambda d: d.drop(columns="m2"), "missing column 'm2'"),
    (lambda d: d.assign(m1=["x", 0, 0, 0, 0]), "column 'm1', row 1: expected a number, got 'x'"),
    (lambda d: d.assign(t=[0.0, 0.5, 0.25, 0.0, 0.25]), "column 't', row 3: expected t strictly increasing"),
    (lambda d: pd.concat([d, d.iloc[[0]]]), "row 6: duplicate row"),
    (lambda d: d.assign(rcc=["DC", "XX", "PO", "", ""]), "column 'rcc', row 2: unknown label 'XX'"),
])
def test_bad_tables(mutate, message):
    with pytest.raises(QSRKError, match=message):
        validate_tracks(mutate(table()), label_sets={"rcc": RCC5})


def test_bad_files(tmp_path):
    with pytest.raises(QSRKError, match="no such file"):
        read_tracks(tmp_path / "missing.csv")
    (tmp_path / "x.txt").write_text("a")
    with pytest.raises(QSRKError, match="expected a .csv or .parquet"):
        read_tracks(tmp_path / "x.txt")
    with pytest.raises(QSRKError, match="expected a .csv or .parquet"):
        write_tracks(table(), tmp_path / "out.json")


def test_read_tracks_needs_only_keys_and_t(tmp_path):
    df = table()[["sequence", "t", "subject", "object", "m1", "rcc"]]
    write_tracks(df, tmp_path / "t.csv")
    assert list(read_tracks(tmp_path / "t.csv").columns) == list(df.columns)
    df.assign(m2=["x", 1, 1, 1, 1]).to_csv(tmp_path / "bad.csv", index=False)  # a metric present is checked
    with pytest.raises(QSRKError, match="column 'm2', row 1: expected a number, got 'x'"):
        read_tracks(tmp_path / "bad.csv")
    with pytest.raises(QSRKError, match=r"missing column 'm3' \(this use needs the metric columns \['m1', 'm3'\]"):
        validate_tracks(df, ["m1", "m3"])


def test_a_table_with_only_the_spec_metrics_goes_through_fit_filter_evaluate(tmp_path, capsys):
    import json

    from qsr_kinematics.cli import main

    spec = {"name": "two_metrics",
            "variables": [{"name": "R", "labels": ["DC", "PO"], "parents": ["R"], "label_column": "rcc"},
                          {"name": "D", "labels": ["near", "far"], "parents": ["D"], "label_column": "qdc"}],
            "observations": [{"name": "g", "metrics": ["m1", "m2"], "given": ["R", "D"], "covariance": "diag"}]}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    rng = np.random.default_rng(0)
    rows = []
    for s in range(6):
        contact = np.arange(30) % 15 < 6
        far = np.arange(30) % 10 < 5
        for k in range(30):
            rows.append({"sequence": f"s{s}", "t": 0.1 * k, "subject": "hand", "object": "cup",
                         "m1": (0.0 if contact[k] else 1.0) + 0.05 * rng.normal(),
                         "m2": (3.0 if far[k] else 0.5) + 0.1 * rng.normal(),
                         "rcc": "PO" if contact[k] else "DC", "qdc": "far" if far[k] else "near"})
    pd.DataFrame(rows).to_csv(tmp_path / "tracks.csv", index=False)
    for argv in (["fit", "--spec", str(tmp_path / "spec.json"), "--tracks", str(tmp_path / "tracks.csv"), "--out",
                  str(tmp_path / "m.npz")],
                 ["filter", "--model", str(tmp_path / "m.npz"), "--tracks", str(tmp_path / "tracks.csv"), "--out",
                  str(tmp_path / "pred.csv")]):
        assert main(argv) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(tmp_path / "pred.csv"), "--truth", str(tmp_path / "tracks.csv"),
                 "--json"]) == 0
    acc = json.loads(capsys.readouterr().out)
    assert acc["rcc"] > 95 and acc["qdc"] > 95 and acc["coverage"] == 100
    # a spec observing a column the table lacks: the error names it
    spec["observations"][0]["metrics"] = ["m1", "m4"]
    (tmp_path / "spec4.json").write_text(json.dumps(spec))
    assert main(["fit", "--spec", str(tmp_path / "spec4.json"), "--tracks", str(tmp_path / "tracks.csv"), "--out",
                 str(tmp_path / "m4.npz")]) == 2
    assert "missing column 'm4'" in capsys.readouterr().err


def test_csv_text_cells_spelled_like_missing_values_stay_text(tmp_path):
    """pandas reads "None", "NA", "null" as missing by default: a contact label "None" or an object called
    "NA" silently became unlabelled rows or an 'empty cell' error. Text columns keep them; numeric columns
    still take those spellings (and NaN, nan) as missing values, parsed by pandas' own reader."""
    path = tmp_path / "t.csv"
    path.write_text("sequence,t,subject,object,m1,m2,extra,contact\n"
                    "v1,0.0,hand,NA,NaN,1.5,NA,None\n"
                    "v1,0.1,hand,NA,0.25,null,2.5,Touch\n"
                    "v1,0.2,hand,NA,nan,1e-3,,null\n")
    back = read_tracks(path)
    assert back["object"].tolist() == ["NA"] * 3 and back["contact"].tolist() == ["None", "Touch", "null"]
    assert back["m1"].dtype == np.float64 and np.isnan(back["m1"][[0, 2]]).all() and back["m1"][1] == 0.25
    assert np.isnan(back["m2"][1]) and back["m2"][2] == 1e-3
    assert back["extra"].dtype == np.float64 and np.isnan(back["extra"][[0, 2]]).all()  # numbers and NA: numeric
    write_tracks(back, tmp_path / "again.csv")
    again = read_tracks(tmp_path / "again.csv")
    pd.testing.assert_frame_equal(again.astype(str), back.astype(str))


def test_a_folder_is_not_reported_as_a_missing_file(tmp_path):
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(QSRKError, match="d.csv: expected a track table, got a folder"):
        read_tracks(tmp_path / "d.csv")
