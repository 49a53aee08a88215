"""Table transforms (qsr_kinematics.transforms, qsrk tracks smooth-rates): causal, and equal to brute force."""

import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.transforms import smooth_rates


def table(seed=0, T=12):
    """Two tracks interleaved row by row (the smoothing must follow each track, not the row order), irregular
    times, a few missing values."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(T):
        for obj in ("cup", "box"):
            rows.append({"sequence": "s", "t": 0.1 * k + rng.uniform(0, 0.05), "subject": "hand", "object": obj,
                         "m1": rng.normal(), "m3": rng.normal(), "m4": rng.normal(), "m5": rng.normal()})
    df = pd.DataFrame(rows)
    df.loc[[6, 9, 10], "m3"] = np.nan
    return df


def windows(df, col, window):
    """Per row: (times, values) of the non-NaN values of its track in the causal window, brute force."""
    out = []
    for i in range(len(df)):
        same = df.index[(df["object"] == df.loc[i, "object"]) & (df.index <= i)]
        w = same[-window:]
        ok = df.loc[w, col].notna()
        out.append((df.loc[w, "t"][ok].to_numpy(), df.loc[w, col][ok].to_numpy()))
    return out


@pytest.mark.parametrize("window", [1, 3, 5])
def test_average_equals_a_brute_force_loop(window):
    df = table()
    got = smooth_rates(df, window)
    for col in ("m3", "m4", "m5"):
        expected = [np.nan if np.isnan(df.loc[i, col]) else v.mean()
                    for i, (_, v) in enumerate(windows(df, col, window))]
        np.testing.assert_allclose(got[col], expected, rtol=1e-12)
    pd.testing.assert_series_equal(got["m1"], df["m1"])  # not a smoothed column


@pytest.mark.parametrize("window,order", [(3, 1), (5, 2), (6, 3), (4, 0)])
def test_savgol_equals_polyfit_at_the_last_point(window, order):
    df = table(1)
    got = smooth_rates(df, window, "savgol", columns=["m3", "m4"], order=order)
    for col in ("m3", "m4"):
        for i, (t, v) in enumerate(windows(df, col, window)):
            if np.isnan(df.loc[i, col]):
                assert np.isnan(got.loc[i, col])
                continue
            deg = min(order, len(v) - 1)
            expected = np.polyval(np.polyfit(t - t[-1], v, deg), 0.0)
            assert got.loc[i, col] == pytest.approx(expected, rel=1e-8, abs=1e-10)


@pytest.mark.parametrize("method", ["average", "savgol"])
def test_smoothing_is_causal(method):
    df = table(2)
    base = smooth_rates(df, 4, method)
    later = df.copy()
    later.loc[15:, ["m3", "m4", "m5"]] += 100.0  # change later values of both tracks
    changed = smooth_rates(later, 4, method)
    pd.testing.assert_frame_equal(base.iloc[:15], changed.iloc[:15])
    assert not np.allclose(base.loc[15:, "m4"], changed.loc[15:, "m4"])


def test_bad_settings_and_missing_columns():
    df = table()
    with pytest.raises(QSRKError, match="window: expected an integer >= 1"):
        smooth_rates(df, 0)
    with pytest.raises(QSRKError, match=r"order: expected an integer in \[0, window - 1\] = \[0, 2\]"):
        smooth_rates(df, 3, "savgol", order=3)
    with pytest.raises(QSRKError, match="method: expected one of"):
        smooth_rates(df, 3, "median")
    with pytest.raises(QSRKError, match="missing column 'm2'"):
        smooth_rates(df, 3, columns=["m2"])


def test_cli_smooth_rates(tmp_path, capsys):
    df = table()
    df.to_csv(tmp_path / "in.csv", index=False)
    code = main(["tracks", "smooth-rates", str(tmp_path / "in.csv"), "--out", str(tmp_path / "out.parquet"),
                 "--window", "3", "--method", "savgol", "--order", "1", "--columns", "m3,m4", "m5"])
    assert code == 0, capsys.readouterr().err
    got = pd.read_parquet(tmp_path / "out.parquet")
    np.testing.assert_allclose(got[["m3", "m4", "m5"]], smooth_rates(df, 3, "savgol", order=1)[["m3", "m4", "m5"]])
    before = (tmp_path / "in.csv").read_bytes()
    code = main(["tracks", "smooth-rates", str(tmp_path / "in.csv"), "--out", str(tmp_path / "in.csv"),
                 "--window", "3"])
    err = capsys.readouterr().err
    assert code == 2 and "which is the input IN" in err and (tmp_path / "in.csv").read_bytes() == before
    # --tracks, as the other commands name their table, is the same input; given twice or not at all, refused
    code = main(["tracks", "smooth-rates", "--tracks", str(tmp_path / "in.csv"), "--out", str(tmp_path / "b.parquet"),
                 "--window", "3", "--method", "savgol", "--order", "1"])
    assert code == 0, capsys.readouterr().err
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "b.parquet"), got)
    for argv in (["--tracks", str(tmp_path / "in.csv"), str(tmp_path / "in.csv")], []):
        capsys.readouterr()
        assert main(["tracks", "smooth-rates", *argv, "--out", str(tmp_path / "c.csv"), "--window", "3"]) == 2
        assert "expected the input table once, as IN or as --tracks" in capsys.readouterr().err
        assert not (tmp_path / "c.csv").exists()
    # --order with the moving average (which has no degree) was ignored in silence
    assert main(["tracks", "smooth-rates", str(tmp_path / "in.csv"), "--out", str(tmp_path / "c.csv"),
                 "--window", "3", "--order", "7"]) == 2
    assert "--order applies to --method savgol, got --method average" in capsys.readouterr().err
    assert not (tmp_path / "c.csv").exists()


def test_savgol_batches_give_the_same_answer(monkeypatch):
    import qsr_kinematics.transforms as transforms

    df = table(3)
    whole = smooth_rates(df, 4, "savgol")
    monkeypatch.setattr(transforms, "SAVGOL_CHUNK", 5)  # batches that split tracks and windows
    pd.testing.assert_frame_equal(smooth_rates(df, 4, "savgol"), whole)
