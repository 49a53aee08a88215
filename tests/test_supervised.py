import numpy as np
import pytest

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit
from qsr_kinematics.learning.supervised import SupervisedOptions, fit_supervised
from qsr_kinematics.model_io import Model
from qsr_kinematics.pipeline import evaluate, predict, sample_tracks, thresholds_predict
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, independent_hmms, qsrnet


def test_counting_recovers_the_sampling_model():
    """Every estimate is within 4 standard errors of the truth, the errors derived from the sample sizes."""
    spec = ModelSpec("s", (Variable("A", ("x", "y", "z"), ("A", "B"), "a"), Variable("B", ("u", "v"), ("B",), "b")),
                     (ObservationGroup("g", ("m1", "m2"), ("A", "B"), "full"),))
    truth = random_params(spec, 0)
    labels, x, _ = sample(spec, truth, 400, 60, seed=1)
    a = 1.0
    # CPT rows: binomial error of each entry from the row's N transitions, plus the pseudo-count's pull
    params, info = fit_supervised(spec, labels, x, np.full(400, 60), SupervisedOptions(pseudo_count=a))
    assert info["transition_counts"][0].sum() == 400 * 59
    for t_true, t_fit, counts in zip(truth.transitions, params.transitions, info["transition_counts"], strict=True):
        p, n_row = np.asarray(t_true, np.float64), counts.sum(-1, keepdims=True)
        assert n_row.min() > 500
        bound = 4 * np.sqrt(p * (1 - p) / n_row) + a * p.shape[-1] / (n_row + a * p.shape[-1])
        assert np.all(np.abs(np.asarray(t_fit) - p) <= bound)
    # Gaussians, as the plain maximum-likelihood estimate (no shrinkage, no floor): per configuration with n
    # samples, the mean's error has sd sqrt(S_jj / n) and the covariance's sd sqrt((S_ij^2 + S_ii S_jj) / n)
    mle, info = fit_supervised(spec, labels, x, np.full(400, 60),
                               SupervisedOptions(mean_strength=0.0, cov_strength=0.0, covariance_floor=0.0))
    n = info["group_counts"][0][..., None]
    assert n.min() > 1000
    cov = np.asarray(truth.observations[0].cov, np.float64)
    var = np.diagonal(cov, axis1=-2, axis2=-1)
    mean_err = np.abs(np.asarray(mle.observations[0].mean) - truth.observations[0].mean)
    assert np.all(mean_err <= 4 * np.sqrt(var / n))
    cov_sd = np.sqrt((cov**2 + var[..., :, None] * var[..., None, :]) / n[..., None])
    assert np.all(np.abs(np.asarray(mle.observations[0].cov) - cov) <= 4 * cov_sd)
    assert np.max(cov_sd / np.sqrt(var[..., :, None] * var[..., None, :])) < 0.05  # i.e. <= 20 % of the scale


def test_a_joint_initial_counts_first_steps_with_unlabelled_variables():
    """QTC is undefined at a recording's first frame: the joint initial still counts the labelled part of each
    first step (its completions share its count evenly), so p(A_0, C_0) is the counted one and B_0 uniform."""
    spec = ModelSpec("s", (Variable("A", ("x", "y"), ("A",), "a"), Variable("B", ("u", "v", "w"), ("B",), "b"),
                           Variable("C", ("p", "q"), ("C",), "c")),
                     (ObservationGroup("g", ("m1",), ("A",), "diag"),), initial="joint")
    rng = np.random.default_rng(0)
    n, T = 300, 4
    labels = np.stack([rng.integers(0, k, (n, T)) for k in (2, 3, 2)], -1).astype(np.int32)
    labels[:, 0, 1] = -1                                  # B never labelled at t = 0
    labels[:5, 0, :] = -1                                 # 5 first steps with nothing labelled: no evidence
    x = rng.normal(size=(n, T, 1)).astype(np.float32)
    a = 1.0
    params, info = fit_supervised(spec, labels, x, np.full(n, T), SupervisedOptions(pseudo_count=a))
    counts = info["initial_counts"][0]
    first = labels[5:, 0]
    want = np.zeros((2, 2))
    np.add.at(want, (first[:, 0], first[:, 2]), 1.0)
    np.testing.assert_allclose(counts.sum(1), want)       # the labelled part, counted as it is
    np.testing.assert_allclose(counts, np.repeat(want[:, None, :] / 3, 3, axis=1))
    np.testing.assert_allclose(params.initial[0], (counts + a) / (counts.sum() + a * 12), rtol=1e-5)  # MAP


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
    assert dbn["rcc"] > ind["rcc"] + 5  # R' | R, Q: lasting containment, PP vs PPi by who moves (q1 / q2)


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


def test_cpt_backoff_shrinks_rows_toward_the_own_parent_row():
    from specs import small_dbn

    from qsr_kinematics.learning.priors import PriorOptions, map_table, map_transitions

    spec = small_dbn("full")  # R | R, Q (3 x 3 -> 3);  Q | Q;  D | D, Q
    rng = np.random.default_rng(0)
    counts = [rng.integers(0, 6, size=(3, 3, 3)).astype(float), rng.integers(0, 6, size=(3, 3)).astype(float),
              rng.integers(0, 6, size=(2, 3, 2)).astype(float)]
    a, b = 0.5, 3.0
    plain = map_transitions(spec, counts, PriorOptions(pseudo_count=a))
    shrunk = map_transitions(spec, counts, PriorOptions(pseudo_count=a, backoff_strength=b))
    for c, p in zip(counts, plain, strict=True):
        np.testing.assert_allclose(p, map_table(c, None, PriorOptions(pseudo_count=a)))
    np.testing.assert_allclose(shrunk[1], plain[1])  # Q has no other parent: nothing to back off to
    for v in (0, 2):  # own parent first: R | R, Q and D | D, Q
        c = counts[v]
        for own in range(c.shape[0]):
            reduced = c[own].sum(0)  # N(own, .) summed over Q
            backoff = (reduced + a) / (reduced + a).sum()
            for q in range(c.shape[1]):
                row = c[own, q] + a + b * backoff
                np.testing.assert_allclose(shrunk[v][own, q], row / row.sum(), rtol=1e-12)


def test_cpt_backoff_recovers_sticky_rows_from_little_data():
    spec = qsrnet()
    truth = random_params(spec, 0)
    labels, x, _ = sample(spec, truth, 5, 40, seed=1)
    visits, _, _ = sample(spec, truth, 100, 60, seed=5)
    prev = visits[:, :-1].reshape(-1, 3)

    def weighted_tv(params, v):
        parents = [spec.index(p) for p in spec.variables[v].parents]
        shape = [spec.sizes[u] for u in parents]
        w = np.bincount(np.ravel_multi_index(tuple(prev[:, u] for u in parents), shape), minlength=np.prod(shape))
        f, t = (np.asarray(p.transitions[v]).reshape(len(w), -1) for p in (params, truth))
        return float(np.sum(w * 0.5 * np.abs(f - t).sum(-1)) / w.sum())

    plain, _ = fit_supervised(spec, labels, x, np.full(5, 40))
    shrunk, _ = fit_supervised(spec, labels, x, np.full(5, 40), SupervisedOptions(backoff_strength=10.0))
    for v in (0, 2):  # R' | R, Q and D' | D, Q: 200 transitions for 135 rows
        assert weighted_tv(shrunk, v) < 0.75 * weighted_tv(plain, v)
    np.testing.assert_allclose(shrunk.transitions[1], plain.transitions[1])
