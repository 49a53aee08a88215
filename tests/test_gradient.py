"""Gradient fitting: the objective and its gradient are the exact ones, and Adam reaches the EM optimum."""

import jax
import numpy as np
import pytest
import reference as ref
from specs import small_dbn

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning.em import EMOptions, array_source, fit_em, prepare_source
from qsr_kinematics.learning.gradient import (
    GradientOptions,
    fit_gradient,
    objective_value,
    to_params,
    to_unconstrained,
)
from qsr_kinematics.learning.priors import log_prior
from qsr_kinematics.params import Gaussian, initial_zero_masks, transition_zero_masks, validate_params
from qsr_kinematics.sampling import random_params, sample


@pytest.mark.parametrize("kind", ["full", "diag", "tied", "spherical"])
def test_round_trip_unconstrained(kind):
    spec = small_dbn(kind, zeros=True)
    params = random_params(spec, 0)
    back = to_params(spec, to_unconstrained(spec, params))
    for a, b in zip(back.transitions + back.initial, params.transitions + params.initial, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(back.observations[0].cov, params.observations[0].cov, atol=1e-5)


def _norm(tree):
    return float(np.sqrt(sum(float(np.sum(np.square(x))) for x in jax.tree.leaves(tree))))


def test_gradient_fit_reaches_the_em_optimum():
    """Both maximise the same log-posterior: at EM's converged MAP the gradient vanishes, and Adam started from a
    perturbed MAP climbs back to EM's value (structural zeros stay exactly 0 all along)."""
    spec = small_dbn("full", zeros=True)
    _, m, _ = sample(spec, random_params(spec, 0), 8, 15, seed=1)
    src = array_source(m)
    prepared = prepare_source(spec, src)
    em_params, em_hist = fit_em(spec, src, random_params(spec, 0), EMOptions(max_iters=300, tol=1e-7,
                                                                              progress=False), prepared)
    best = em_hist["log_posterior"][-1]
    opt = GradientOptions(max_iters=150, learning_rate=0.01, patience=1000, progress=False)
    value, grad, _ = objective_value(spec, to_unconstrained(spec, em_params), src, prepared, opt)
    assert value == pytest.approx(best, abs=1e-3 * abs(best))  # the same objective as EM's log-posterior
    _, grad_random, _ = objective_value(spec, to_unconstrained(spec, random_params(spec, 3)), src, prepared, opt)
    assert _norm(grad) < 1e-3 * _norm(grad_random)  # a stationary point (measured: 6e-5)
    rng = np.random.default_rng(0)
    tmasks, imasks = transition_zero_masks(spec), initial_zero_masks(spec)
    start = em_params._replace(  # 30 % of each table moved to uniform, means shifted by 2 cm
        initial=tuple((0.7 * p + 0.3 * k / k.sum()).astype(np.float32) for p, k in zip(em_params.initial, imasks,
                                                                                       strict=True)),
        transitions=tuple((0.7 * t + 0.3 * k / k.sum(-1, keepdims=True)).astype(np.float32)
                          for t, k in zip(em_params.transitions, tmasks, strict=True)),
        observations=tuple(Gaussian((g.mean + 0.02 * rng.normal(size=g.mean.shape)).astype(np.float32), g.cov)
                           for g in em_params.observations))
    params, hist = fit_gradient(spec, src, start, opt, prepared)
    gap = best - hist["objective"][0]
    assert gap > 100  # the perturbation costs something (measured: 229 nats)
    assert best - 0.01 * gap <= hist["best_objective"] <= best + 1e-3 * abs(best)  # measured: 99.9 % closed
    validate_params(spec, params)


def test_discriminative_objective_is_the_conditional_log_likelihood():
    """objective = log p(labels | m) + log prior, checked against the dense brute-force model; it is <= the log
    prior (a conditional probability), and Adam raises it."""
    spec = small_dbn("full", zeros=True)
    labels, m, _ = sample(spec, random_params(spec, 0), 3, 8, seed=1)
    labels = np.where(np.random.default_rng(0).random(labels.shape) < 0.5, labels, -1).astype(np.int32)
    src = array_source(m, None, labels)
    prepared = prepare_source(spec, src)
    start = random_params(spec, 3)
    opt = GradientOptions(max_iters=40, learning_rate=0.01, objective="discriminative", progress=False)
    value, _, _ = objective_value(spec, to_unconstrained(spec, start), src, prepared, opt)
    states, init, trans = ref.dense_model(spec, start)
    conditional = 0.0
    for b in range(len(m)):
        ll = ref.emission_loglik(spec, start, states, m[b].astype(np.float64))
        allowed = np.array([[all(lab[v] < 0 or lab[v] == z[v] for v in range(3)) for z in states]
                            for lab in labels[b]])
        with np.errstate(divide="ignore"):
            clamped = ref.forward_backward(init, trans, ll + np.log(allowed))[0]
        conditional += clamped - ref.forward_backward(init, trans, ll)[0]
    prior = float(log_prior(spec, to_params(spec, to_unconstrained(spec, start)), prepared.hyper, opt.prior))
    assert value == pytest.approx(conditional + prior, rel=1e-4)
    params, hist = fit_gradient(spec, src, start, opt, prepared)
    fitted_prior = float(log_prior(spec, params, prepared.hyper, opt.prior))
    assert hist["best_objective"] - fitted_prior <= 1e-3  # log p(labels | m) <= 0
    assert hist["best_objective"] > value + 0.5 * abs(conditional)  # at least half the conditional gap closed
    validate_params(spec, params)


def test_discriminative_needs_labels():
    spec = small_dbn("full")
    _, m, _ = sample(spec, random_params(spec, 0), 2, 5, seed=1)
    with pytest.raises(QSRKError, match="discriminative"):
        fit_gradient(spec, array_source(m), random_params(spec, 1),
                     GradientOptions(max_iters=1, objective="discriminative", progress=False))
    with pytest.raises(QSRKError, match="objective"):
        GradientOptions(objective="other")
