"""The calculi preset (qsrnet(observations="calculi"), --spec qsrnet-calculi): it cannot lose to the rule that
defines the labels on noise-free metrics, and it runs by name from the CLI."""

import numpy as np
import pytest

from qsr_kinematics.calculi import threshold_labels
from qsr_kinematics.cli import main
from qsr_kinematics.learning import fit
from qsr_kinematics.model_io import Model
from qsr_kinematics.pipeline import evaluate, predict, sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import load_spec, qsrnet


@pytest.fixture(scope="module")
def exact_tables():
    """Metrics sampled from a random qsrnet model, QTC and QDC relabelled by the calculi's thresholds: labels
    that are exactly intervals of the metrics, as SimKitchen's exact metrics are."""
    truth = Model(qsrnet(), random_params(qsrnet(), 0))
    out = []
    for seed in (1, 2):
        df = sample_tracks(truth, 30, 60, seed=seed)
        rules = threshold_labels(df[["m1", "m2", "m3", "m4", "m5"]].to_numpy())
        df["qtc"], df["qdc"] = rules["qtc"], rules["qdc"]
        out.append(df)
    return out


def test_the_calculi_preset_reproduces_threshold_labels_and_beats_one_gaussian(exact_tables):
    train, test = exact_tables
    calculi = evaluate(predict(fit(qsrnet(observations="calculi"), train), test), test)
    gaussian = evaluate(predict(fit(qsrnet(), train), test), test)
    assert calculi["qtc"] >= 99.5 and calculi["qdc"] >= 99.5
    assert calculi["qtc"] > gaussian["qtc"] and calculi["qdc"] > gaussian["qdc"]


def test_the_preset_runs_by_name_from_the_cli(exact_tables, tmp_path, capsys):
    spec = load_spec("qsrnet-calculi")
    assert spec == qsrnet(observations="calculi") and [g.kind for g in spec.observations] == [
        "threshold", "student_t", "threshold", "threshold", "threshold", "threshold"]
    train, test = exact_tables
    train.to_csv(tmp_path / "train.csv", index=False)
    test.to_csv(tmp_path / "test.csv", index=False)
    assert main(["fit", "--spec", "qsrnet-calculi", "--tracks", str(tmp_path / "train.csv"), "--out",
                 str(tmp_path / "m.npz")]) == 0
    assert main(["show", str(tmp_path / "m.npz")]) == 0
    assert "noisy threshold): intervals -, 0, + cut at -0.05, 0.05" in capsys.readouterr().out
    assert main(["filter", "--model", str(tmp_path / "m.npz"), "--tracks", str(tmp_path / "test.csv"), "--out",
                 str(tmp_path / "pred.csv")]) == 0
    assert main(["baseline", "--spec", "qsrnet-calculi", "--tracks", str(tmp_path / "test.csv"), "--out",
                 str(tmp_path / "base.csv")]) == 0
    import pandas as pd

    pred, base = pd.read_csv(tmp_path / "pred.csv"), pd.read_csv(tmp_path / "base.csv")
    assert np.mean(pred["qdc"] == base["qdc"]) > 0.99  # the model and its own rule agree on exact metrics


def test_the_visibility_preset_observes_visibility_from_the_since_seen_columns():
    from perception import visibility

    labels = visibility([0, 0, np.nan, 2, 0], [0, 3, 0, np.nan, 1])
    assert labels.tolist() == ["seen", "unseen", "never_seen", "never_seen", "unseen"]
    spec = load_spec("qsrnet-calculi-visibility")
    v = spec.variable("V")
    assert v.observed and v.label_column == "visibility" and v.parents == ("V", "R", "D")
    assert spec.num_states == 3 * qsrnet(observations="calculi").num_states
    without_v = qsrnet(observations="calculi", contact_metrics=("m1", "m2", "m3", "m4", "m5"), outliers=True)
    contact = [g for g in spec.observations if g.name == "contact"]
    assert len(contact) == 1 and contact[0].given == ("R", "D", "V")  # carried metrics: their own density
    assert [g for g in spec.observations if g.name != "contact"] == [
        g for g in without_v.observations if g.name != "contact"]
    assert [g for g in without_v.observations if g.name == "contact"][0].given == ("R", "D")
    assert all(g.outliers for g in spec.observations if g.kind == "threshold")
    assert type(spec).from_json(spec.to_json()) == spec


def test_calculi_eval_smoke_on_simkitchen_exact_metrics(tmp_path, capsys):
    """experiments.calculi_eval at a smoke size (3 videos per object set: 2 for fitting, 1 held out, and set
    B): on SimKitchen's exact metrics the calculi preset is within 0.5 points of the thresholds on QTC and QDC
    and not below the one-Gaussian DBN on any calculus, on set A held out and on set B (issue #11)."""
    from experiments.calculi_eval import main as calculi_eval

    assert calculi_eval(["--videos", "3", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    blocks = out.split("SimKitchen exact metrics, ")[1:]
    assert len(blocks) == 2
    for block in blocks:
        rows = {}
        for line in block.splitlines()[2:5]:
            name, values = line[:24].strip(), [float(v.rstrip("%")) for v in line[24:].split()]
            rows[name] = dict(zip(("rcc", "qtc", "qdc"), values, strict=True))
        calculi, gaussian, rule = rows["qsrnet-calculi"], rows["qsrnet (one Gaussian)"], rows["thresholds baseline"]
        assert all(calculi[c] >= rule[c] - 0.5 for c in ("qtc", "qdc")), block
        assert all(calculi[c] >= gaussian[c] for c in ("rcc", "qtc", "qdc")), block
