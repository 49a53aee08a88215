import numpy as np
import pytest

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit_supervised
from qsr_kinematics.model_io import Model
from qsr_kinematics.pipeline import evaluate, fit, predict, sample_tracks, thresholds_predict
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, independent_hmms, qsrnet


def test_counting_recovers_the_sampling_model():
    spec = ModelSpec("s", (Variable("A", ("x", "y", "z"), ("A", "B"), "a"), Variable("B", ("u", "v"), ("B",), "b")),
                     (ObservationGroup("g", ("m1", "m2"), ("A", "B"), "full"),))
    truth = random_params(spec, 0)
    labels, x, _ = sample(spec, truth, 400, 60, seed=1)
    params, info = fit_supervised(spec, labels, x, np.full(400, 60))
    for t_true, t_fit in zip(truth.transitions, params.transitions, strict=True):
        tv = 0.5 * np.abs(np.asarray(t_true) - np.asarray(t_fit)).sum(-1).max()
        assert tv < 0.08
    np.testing.assert_allclose(params.observations[0].mean, truth.observations[0].mean, atol=0.03)
    np.testing.assert_allclose(params.observations[0].cov, truth.observations[0].cov, atol=0.01)
    assert info["transition_counts"][0].sum() == 400 * 59


def test_unseen_configurations_back_off_to_finite_values():
    spec = qsrnet()
    truth = random_params(spec, 2)
    labels, x, _ = sample(spec, truth, 3, 20, seed=0)  # far fewer samples than the 675 joint states
    params, _ = fit_supervised(spec, labels, x, np.full(3, 20))
    cov = np.asarray(params.observations[0].cov)
    assert np.isfinite(cov).all() and (np.linalg.eigvalsh(cov.reshape(-1, 5, 5)) > 0).all()
    assert np.isfinite(np.asarray(params.observations[0].mean)).all()


def test_kinematic_dbn_beats_the_ablation_and_thresholds_on_its_own_data():
    truth = Model(qsrnet(), random_params(qsrnet(), 0))
    train, test = sample_tracks(truth, 120, 80, seed=1), sample_tracks(truth, 40, 80, seed=2)
    dbn = evaluate(predict(fit(qsrnet(), train), test, "filter"), test)
    ind = evaluate(predict(fit(independent_hmms(), train), test, "filter"), test)
    thr = evaluate(thresholds_predict(test), test)
    for c in ("rcc", "qtc", "qdc"):
        assert dbn[c] > ind[c] - 0.5 and dbn[c] > thr[c]
    assert dbn["rcc"] > ind["rcc"] + 5  # the coupling to Q is what tells PO/PP/PPi/EQ apart here


def test_bad_input():
    spec = qsrnet()
    labels, x, _ = sample(spec, random_params(spec, 0), 2, 5, seed=0)
    with pytest.raises(QSRKError, match="no labelled transitions"):
        fit_supervised(spec, np.full_like(labels, -1), x, np.full(2, 5))
    x[..., 1] = np.nan
    with pytest.raises(QSRKError, match="complete labelled rows"):
        fit_supervised(spec, labels, x, np.full(2, 5))
    df = sample_tracks(Model(spec, random_params(spec, 0)), 2, 5).drop(columns="qdc")
    with pytest.raises(QSRKError, match="needs a label column"):
        fit(spec, df)


def test_evaluate_is_per_pair_then_averaged():
    import pandas as pd

    truth = pd.DataFrame({"sequence": ["s"] * 4, "t": [0.0, 1, 0, 1], "subject": ["a", "a", "b", "b"],
                          "object": ["o"] * 4, "rcc": ["DC", "DC", "PO", ""]})
    pred = truth.assign(rcc=["DC", "PO", "PO", "DC"])
    # pair (a, o): 1/2 correct; pair (b, o): 1/1 (the unlabelled step is not scored) -> mean 75 %
    assert evaluate(pred, truth) == {"rcc": 75.0}
    assert evaluate(pred.iloc[:1], truth)["rcc"] == pytest.approx(100 * (0.5 + 0) / 2)
