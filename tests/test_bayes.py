"""The Bayesian option: NUTS over the CPTs of a tiny spec with the engine's exact marginal likelihood."""

import numpy as np

from qsr_kinematics.bayes import BayesOptions, fit_bayes
from qsr_kinematics.em import Chunk
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, TransitionZero, Variable


def test_nuts_smoke_credible_intervals():
    spec = ModelSpec("tiny", (Variable("A", ("x", "y"), ("A",), "a"), Variable("B", ("u", "v", "w"), ("B",), "b")),
                     (ObservationGroup("g", ("m1", "m2"), ("A", "B"), "diag"),),
                     transition_zeros=(TransitionZero("B", "w", {"B": "u"}),))
    truth = random_params(spec, 0)
    _, m, _ = sample(spec, truth, 4, 15, seed=1)
    params, hist = fit_bayes(spec, Chunk(m, np.full(4, 15, np.int32)), random_params(spec, 2),
                             BayesOptions(num_samples=40, num_warmup=40, progress=False, em_iters=5))
    lo, hi = hist["credible_intervals"]["A"]
    assert lo.shape == (2, 2) and np.all(lo <= hi) and np.all((lo >= 0) & (hi <= 1))
    assert np.all(hi - lo > 0)  # a posterior, not a point
    b = np.asarray(params.transitions[1])
    assert b[0, 2] == 0.0  # structural zero honoured by every sample
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-5)
    assert np.isfinite(hist["log_posterior"][-1])
