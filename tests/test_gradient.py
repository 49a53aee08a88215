"""Gradient fitting: the objective increases, parameters stay valid, both objectives run."""

import numpy as np
import pytest
from specs import small_dbn

from qsr_kinematics.em import array_source
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.gradient import (
    GradientOptions,
    fit_gradient,
    to_params,
    to_unconstrained,
)
from qsr_kinematics.params import validate_params
from qsr_kinematics.sampling import random_params, sample


@pytest.mark.parametrize("kind", ["full", "diag", "tied", "spherical"])
def test_round_trip_unconstrained(kind):
    spec = small_dbn(kind, zeros=True)
    params = random_params(spec, 0)
    back = to_params(spec, to_unconstrained(spec, params))
    for a, b in zip(back.transitions, params.transitions, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(back.observations[0].cov, params.observations[0].cov, atol=1e-5)


@pytest.mark.parametrize("objective", ["generative", "discriminative"])
def test_gradient_fit_increases_objective_and_stays_valid(objective):
    spec = small_dbn("full", zeros=True)
    truth = random_params(spec, 0)
    labels, m, _ = sample(spec, truth, 6, 10, seed=1)
    labels = np.where(np.random.default_rng(0).random(labels.shape) < 0.5, labels, -1).astype(np.int32)
    src = array_source(m, None, labels)
    # the sampled contact metrics spread by millimetres: Adam steps of 0.05 overshoot them at first
    params, hist = fit_gradient(spec, src, random_params(spec, 3),
                                GradientOptions(max_iters=15, learning_rate=0.01, objective=objective,
                                                progress=False))
    obj = np.array(hist["objective"])
    assert hist["best_objective"] > obj[0] + 1.0
    validate_params(spec, params)


def test_discriminative_needs_labels():
    spec = small_dbn("full")
    _, m, _ = sample(spec, random_params(spec, 0), 2, 5, seed=1)
    with pytest.raises(QSRKError, match="discriminative"):
        fit_gradient(spec, array_source(m), random_params(spec, 1),
                     GradientOptions(max_iters=1, objective="discriminative", progress=False))
    with pytest.raises(QSRKError, match="objective"):
        GradientOptions(objective="other")
