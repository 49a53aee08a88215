"""CLI audit: user mistakes the other CLI tests do not reach give one line on stderr, exit status 2, nothing
written (header-only Parquet fits, datetime times, empty keys in evaluate, bad --columns, negative seeds)."""

from __future__ import annotations

import pandas as pd
import pytest
import test_cli_safety
from test_cli_safety import assert_refused, run

from qsr_kinematics.model_io import Model
from qsr_kinematics.pipeline import sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import qsrnet

video = test_cli_safety.video  # the same one-video SimKitchen fixture


@pytest.fixture(scope="module")
def table() -> pd.DataFrame:
    """A small labelled qsrnet table (3 sequences x 8 steps)."""
    return sample_tracks(Model(qsrnet(), random_params(qsrnet(), 0)), 3, 8, seed=1)


@pytest.mark.parametrize("method", ["supervised", "em"])
@pytest.mark.parametrize("suffix", [".parquet", ".pq"])
def test_fit_refuses_a_header_only_parquet_table(table, tmp_path, capsys, method, suffix):
    # Parquet streams in chunks, so no reader saw the whole (empty) table: supervised crashed with a
    # traceback (max() of no chunks) and em blamed column 'm1' for being all NaN
    header = tmp_path / f"header{suffix}"
    table.iloc[:0].to_parquet(header, index=False)
    out = tmp_path / "m.npz"
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", header, "--out", out, "--method", method,
                            "--no-progress"], "expected at least one row, got none (a header without data)",
                   keep=[header], absent=[out])


def test_datetime_times_are_refused_not_read_as_nanoseconds(table, tmp_path, capsys):
    # pd.to_numeric turned a datetime t into nanoseconds: filter wrote date strings as t, which evaluate and fit
    # then refused; an epoch timestamp was refused as "|value| > 1e15 ... nanometres"
    dated = table.assign(t=pd.Timestamp("2024-01-01") + pd.to_timedelta(table["t"], unit="s"))
    path = tmp_path / "dated.parquet"
    dated.to_parquet(path, index=False)
    message = "column 't': expected seconds"
    for argv in (["tracks", "smooth-rates", path, "--out", tmp_path / "r.csv", "--window", 2],
                 ["baseline", "--spec", "qsrnet", "--tracks", path, "--out", tmp_path / "b.csv"],
                 ["evaluate", "--pred", path, "--truth", path]):
        line = assert_refused(capsys, argv, message, keep=[path], absent=[tmp_path / "r.csv", tmp_path / "b.csv"])
        assert "datetime64" in line


def test_evaluate_refuses_empty_key_cells(table, tmp_path, capsys):
    # every other reader refuses an empty sequence / subject / object cell; evaluate scored such rows
    bad = table.copy()
    bad.loc[3, "subject"] = ""
    bad.loc[5, "sequence"] = None
    path = tmp_path / "bad.csv"
    bad.to_csv(path, index=False)
    good = tmp_path / "good.csv"
    table.to_csv(good, index=False)
    assert_refused(capsys, ["evaluate", "--pred", path, "--truth", path], "column 'sequence', row 6: expected a "
                   "name, got an empty cell")
    assert_refused(capsys, ["evaluate", "--pred", good, "--truth", path], "column 'sequence', row 6")
    code, out, _ = run(capsys, "evaluate", "--pred", good, "--truth", good)
    assert code == 0 and "rcc: 100.00%" in out


@pytest.mark.parametrize("columns,message", [
    (",", "--columns: expected label column names separated by commas, got ','"),
    ("", "--columns: expected label column names"),
    ("rcc,rcc", "--columns: expected each label column once, got ['rcc'] more than once"),
    ("sequence", "got the row key column(s) ['sequence']"),
    ("qdc,t", "got the row key column(s) ['t']"),
])
def test_evaluate_refuses_bad_columns(table, tmp_path, capsys, columns, message):
    path = tmp_path / "truth.csv"
    table.to_csv(path, index=False)
    assert_refused(capsys, ["evaluate", "--pred", path, "--truth", path, "--columns", columns], message)


def test_evaluate_columns_still_scores_the_named_columns(table, tmp_path, capsys):
    path = tmp_path / "truth.csv"
    table.to_csv(path, index=False)
    code, out, _ = run(capsys, "evaluate", "--pred", path, "--truth", path, "--columns", " rcc , qdc")
    assert code == 0 and out.splitlines()[:2] == ["rcc: 100.00%", "qdc: 100.00%"]


def test_negative_seeds_are_refused(table, tmp_path, capsys):
    # numpy's SeedSequence raised ValueError (a traceback) for a random start or a sample with a negative seed
    path = tmp_path / "train.csv"
    table.to_csv(path, index=False)
    assert_refused(capsys, ["sample", "--spec", "qsrnet", "--seed", -5, "--sequences", 2, "--steps", 3,
                            "--out", tmp_path / "s.csv"], "--seed: expected an integer >= 0, got -5",
                   absent=[tmp_path / "s.csv"])
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", path, "--out", tmp_path / "m.npz", "--method",
                            "em", "--init", "random", "--seed", -1, "--no-progress"],
                   "--seed: expected an integer >= 0, got -1", keep=[path], absent=[tmp_path / "m.npz"])


def test_a_float32_time_survives_a_csv_output(table, tmp_path, capsys):
    # t = k / 3 in float32 was written to CSV as 0.33333334, which reads back as another float64: evaluate of
    # the CSV output against its Parquet input found a prediction for one row in three
    src = table.assign(t=(table.groupby("sequence").cumcount() / 3).astype("float32"))
    truth = tmp_path / "truth.parquet"
    src.to_parquet(truth, index=False)
    out = tmp_path / "smoothed.csv"
    assert run(capsys, "tracks", "smooth-rates", truth, "--out", out, "--window", 2)[0] == 0
    code, text, err = run(capsys, "evaluate", "--pred", out, "--truth", truth, "--json")
    assert code == 0, err
    assert '"coverage": 100.0' in text and '"rcc": 100.0' in text


def test_a_fractional_model_format_is_refused(tmp_path, capsys):
    import numpy as np

    from qsr_kinematics.model_io import save_model

    path = tmp_path / "m.npz"
    save_model(Model(qsrnet(), random_params(qsrnet(), 0)), path)
    entries = dict(np.load(path))
    entries["format"] = np.array(1.7)  # int() made it format 1
    np.savez(path, **entries)
    assert_refused(capsys, ["show", path], "format: expected an integer, got array(1.7)", keep=[path])


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_overlay_takes_the_predictions_of_viterbi_and_baseline(video, tmp_path, capsys, suffix):
    # overlay --tracks takes "a prediction (qsrk filter/smooth/viterbi)", but the predictions dropped the input's
    # frame column, so overlay refused every one of them ("expected a 'frame' column")
    truth = video / "tracks.parquet"
    from qsr_kinematics.model_io import save_model

    model = tmp_path / "m.npz"
    save_model(Model(qsrnet(), random_params(qsrnet(), 0)), model)
    frames = pd.read_parquet(truth)["frame"].to_numpy()
    for argv in (["viterbi", "--model", model], ["baseline", "--spec", "qsrnet"]):
        pred = tmp_path / f"{argv[0]}{suffix}"
        assert run(capsys, *argv, "--tracks", truth, "--out", pred)[0] == 0
        table = pd.read_csv(pred) if suffix == ".csv" else pd.read_parquet(pred)
        assert list(table.columns[:5]) == ["sequence", "t", "frame", "subject", "object"]
        assert (table["frame"].to_numpy() == frames).all()
        gif = tmp_path / f"{argv[0]}.gif"
        code, out, err = run(capsys, "overlay", video, "--masks", "--tracks", pred, "--out", gif, "--max-frames",
                             2, "--no-progress")
        assert code == 0, err
        assert gif.stat().st_size > 0
        code, out, err = run(capsys, "evaluate", "--pred", pred, "--truth", truth, "--json")
        assert code == 0 and '"coverage": 100.0' in out, err
