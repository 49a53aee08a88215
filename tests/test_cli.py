"""The qsrk command line, run in-process: the documented commands work and bad input gives one line, exit 2."""

import json

import pandas as pd
import pytest

from qsr_kinematics.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sample_fit_filter_smooth_viterbi_evaluate(tmp_path, capsys):
    tr, te = str(tmp_path / "train.parquet"), str(tmp_path / "test.csv")
    assert run(capsys, "sample", "--spec", "qsrnet", "--seed", "1", "--sequences", "80", "--steps", "40",
               "--out", tr, "--save-model", str(tmp_path / "true.npz"))[0] == 0
    assert run(capsys, "sample", "--model", str(tmp_path / "true.npz"), "--seed", "2", "--sequences", "4",
               "--steps", "40", "--out", te)[0] == 0
    code, out, _ = run(capsys, "fit", "--spec", "qsrnet", "--tracks", tr, "--out", str(tmp_path / "m.npz"))
    assert code == 0 and "675 joint states" in out
    for mode in ("filter", "smooth", "viterbi"):
        pred = str(tmp_path / f"{mode}.csv")
        assert run(capsys, mode, "--model", str(tmp_path / "m.npz"), "--tracks", te, "--out", pred)[0] == 0
        df = pd.read_csv(pred)
        assert {"rcc", "qtc", "qdc"} <= set(df.columns) and len(df) == 160
        if mode != "viterbi":
            p = df[[c for c in df.columns if c.startswith("p(rcc=")]].to_numpy()
            assert p.shape[1] == 5 and abs(p.sum(1) - 1).max() < 1e-4
        code, out, _ = run(capsys, "evaluate", "--pred", pred, "--truth", te, "--json")
        acc = json.loads(out)
        assert code == 0 and set(acc) == {"rcc", "qtc", "qdc", "coverage", "per"}
        assert acc["coverage"] == 100 and acc["per"] == "pair"
        assert all(0 <= acc[k] <= 100 for k in ("rcc", "qtc", "qdc"))
        assert acc["qdc"] > 80


@pytest.mark.parametrize("argv,message", [
    (["fit", "--spec", "nope", "--tracks", "x.csv", "--out", "m.npz"], "neither a preset"),
    (["fit", "--spec", "qsrnet", "--tracks", "missing.csv", "--out", "m.npz"], "no such file"),
    (["filter", "--model", "missing.npz", "--tracks", "x.csv", "--out", "o.csv"], "no such model file"),
    (["sample", "--sequences", "2", "--steps", "3", "--out", "o.csv"], "exactly one of --model"),
    (["sample", "--spec", "independent", "--sequences", "2", "--steps", "3", "--out", "o.csv"], "not a generative"),
    (["fit", "--spec", "qsrnet", "--tracks", "x.csv", "--out", "m.npz", "--batch-size", "-3"],
     "--batch-size: expected an integer >= 1, got -3"),
    # argparse's own refusals: one line too, the usage block one --help away (it printed 13 lines)
    (["fit", "--spec", "qsrnet", "--tracks", "x.csv", "--out", "m.npz", "--method", "bogus"],
     "qsrk fit: error: argument --method: invalid choice: 'bogus'"),
    (["fit", "--spec", "qsrnet", "--tracks", "x.csv"], "required: --out (see qsrk fit --help)"),
    (["tracks", "smooth-rates", "x.csv", "--out", "o.csv", "--window", "2"], "qsrk tracks smooth-rates: error: x.csv: no such"),
])
def test_errors_are_one_line_with_status_2(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    try:
        code, out, err = run(capsys, *argv)
    except SystemExit as exit_:  # argparse exits
        code, err = exit_.code, capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_bad_table_names_column_and_row(tmp_path, capsys):
    df = pd.DataFrame({"sequence": ["a", "a"], "t": [0.0, 0.25], "subject": "h", "object": "o", "m1": [1.0, 2],
                       "m2": 1.0, "m3": 0.0, "m4": 0.0, "m5": 0.0, "rcc": ["DC", "XX"], "qtc": "0,0,0",
                       "qdc": "close"})
    df.to_csv(tmp_path / "bad.csv", index=False)
    code, _, err = run(capsys, "fit", "--spec", "qsrnet", "--tracks", str(tmp_path / "bad.csv"), "--out",
                       str(tmp_path / "m.npz"))
    assert code == 2 and "column 'rcc', row 2: unknown label 'XX'" in err
    assert not (tmp_path / "m.npz").exists()
