"""The real-data workflow end to end (docs/real-data.md): boxes in pixels -> qsrk boxes -> a custom spec ->
qsrk fit (supervised, and EM from 10 % labels) -> qsrk filter -> qsrk evaluate, against qsrk baseline."""

import json
import pathlib

import numpy as np
import pandas as pd
import pytest

from experiments.boxworld import generate
from qsr_kinematics.cli import main

SPEC = pathlib.Path(__file__).parent.parent / "docs" / "examples" / "boxworld_spec.json"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("boxworld")
    for name, seed, n in (("train", 0, 10), ("test", 1, 5)):
        boxes, labels = generate(sequences=n, frames=120, seed=seed)
        boxes.to_csv(d / f"{name}_boxes.csv", index=False)
        labels.to_csv(d / f"{name}_labels.csv", index=False)
        assert main(["boxes", str(d / f"{name}_boxes.csv"), "--labels", str(d / f"{name}_labels.csv"),
                     "--out", str(d / f"{name}.parquet")]) == 0
    return d


def _scores(capsys, pred, truth):
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(pred), "--truth", str(truth), "--columns", "rcc,qtc", "--missing",
                 "wrong", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_baseline_is_the_declared_rule(workdir):
    assert main(["baseline", "--spec", str(SPEC), "--tracks", str(workdir / "test.parquet"), "--out",
                 str(workdir / "base.csv")]) == 0
    base = pd.read_csv(workdir / "base.csv", keep_default_na=False)
    tracks = pd.read_parquet(workdir / "test.parquet")
    m6, m3 = tracks["m6"].to_numpy(), tracks["m3"].to_numpy()
    rcc = np.where(np.isnan(m6), "", np.where(m6 >= 0.9, "PP", np.where(m6 >= 1e-9, "PO", "DC")))
    qtc = np.where(np.isnan(m3), "", np.where(m3 >= 20, "+", np.where(m3 >= -20, "0", "-")))
    np.testing.assert_array_equal(base["rcc"].to_numpy(), rcc)
    np.testing.assert_array_equal(base["qtc"].to_numpy(), qtc)


@pytest.mark.parametrize("method", ["supervised", "em"])
def test_a_fitted_dbn_beats_the_rule_on_noisy_boxes(workdir, capsys, method):
    train = workdir / "train.parquet"
    if method == "em":  # 10 % of the steps labelled
        table = pd.read_parquet(train)
        keep = np.random.default_rng(0).random(len(table)) < 0.1
        for col in ("rcc", "qtc"):
            table[col] = table[col].where(keep, "")
        train = workdir / "train_10pc.parquet"
        table.to_parquet(train, index=False)
    args = ["fit", "--spec", str(SPEC), "--tracks", str(train), "--out", str(workdir / f"{method}.npz"),
            "--method", method] + (["--no-progress", "--max-iters", "30"] if method == "em" else [])
    assert main(args) == 0
    assert main(["filter", "--model", str(workdir / f"{method}.npz"), "--tracks", str(workdir / "test.parquet"),
                 "--out", str(workdir / f"{method}.csv")]) == 0
    if not (workdir / "base.csv").exists():
        main(["baseline", "--spec", str(SPEC), "--tracks", str(workdir / "test.parquet"), "--out",
              str(workdir / "base.csv")])
    dbn = _scores(capsys, workdir / f"{method}.csv", workdir / "test.parquet")
    rule = _scores(capsys, workdir / "base.csv", workdir / "test.parquet")
    assert dbn["rcc"] > rule["rcc"] + 2 and dbn["qtc"] > rule["qtc"] + 5
