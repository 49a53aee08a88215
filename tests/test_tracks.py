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
