"""The Bayesian option: NUTS over the CPTs of a tiny spec with the engine's exact marginal likelihood.

With every step labelled (clamped) the likelihood of the CPTs is prod theta^counts (the metrics' density given
the labels does not depend on them), so the posterior is conjugate: each allowed row is Dirichlet(1 + a + N) and
each entry's marginal is Beta. The sampler must reproduce those means and credible intervals.
"""

import numpy as np
from scipy import stats

from qsr_kinematics.learning.bayes import BayesOptions, fit_bayes
from qsr_kinematics.learning.em import Chunk
from qsr_kinematics.learning.supervised import count_statistics
from qsr_kinematics.params import transition_zero_masks
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, TransitionZero, Variable

SAMPLES = 100


def test_nuts_matches_the_conjugate_dirichlet_posterior():
    spec = ModelSpec("tiny", (Variable("A", ("x", "y"), ("A",), "a"), Variable("B", ("u", "v", "w"), ("B",), "b")),
                     (ObservationGroup("g", ("m1", "m2"), ("A", "B"), "diag"),),
                     transition_zeros=(TransitionZero("B", "w", {"B": "u"}),))
    labels, m, _ = sample(spec, random_params(spec, 0), 6, 12, seed=1)
    lengths = np.full(6, 12, np.int32)
    opt = BayesOptions(num_samples=SAMPLES, num_warmup=SAMPLES, progress=False, em_iters=2)
    params, hist = fit_bayes(spec, Chunk(m, lengths, labels), random_params(spec, 2), opt)
    init_counts, counts = count_statistics(spec, labels, lengths)
    a = opt.prior.pseudo_count
    tables = [(name, (c + 1 + a) * mask, hist["posterior_mean"][name], hist["credible_intervals"][name])
              for name, c, mask in zip(("A", "B"), counts, transition_zero_masks(spec), strict=True)]
    alpha0 = (init_counts[0] + 1 + a).reshape(1, -1)  # the joint initial table: one row of 6 states
    tables.append(("initial", alpha0, np.asarray(params.initial[0]).reshape(1, -1), None))
    for name, alpha, mean, interval in tables:
        total = alpha.sum(-1, keepdims=True)
        exact = alpha / total
        sd = np.sqrt(exact * (1 - exact) / (total + 1))
        # Monte Carlo error of a mean of SAMPLES draws, allowing an effective sample size of SAMPLES / 2
        assert np.all(np.abs(mean - exact) <= 4 * sd / np.sqrt(SAMPLES / 2) + 1e-6), (name, mean, exact)
        if interval is None:
            continue
        lo, hi = interval
        allowed = alpha > 0
        beta_lo = stats.beta.ppf(0.025, alpha[allowed], (total - alpha)[allowed])
        beta_hi = stats.beta.ppf(0.975, alpha[allowed], (total - alpha)[allowed])
        ratio = (hi - lo)[allowed] / (beta_hi - beta_lo)
        assert np.all((ratio > 0.7) & (ratio < 1.3)), (name, ratio)  # a posterior of the right spread
    b = np.asarray(params.transitions[1])
    assert b[0, 2] == 0.0  # the structural zero is honoured by every sample
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-5)
    assert np.isfinite(hist["log_posterior"][-1])
