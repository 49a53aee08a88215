"""Invariants of the engine (hypothesis): normalisation, padding, missing data, the ablation as one engine."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from specs import ALL_SMALL

from qsr_kinematics.inference import engine_for
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, independent_hmms

SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SPEC = ALL_SMALL[5]  # full covariance with structural zeros


def data(seed, b=3, t=8, holes=0.25):
    params = random_params(SPEC, seed)
    _, x, _ = sample(SPEC, params, b, t, seed=seed + 1)
    rng = np.random.default_rng(seed)
    x[rng.random(x.shape) < holes] = np.nan
    return params, x


@SETTINGS
@given(seed=st.integers(0, 10_000))
def test_marginals_are_distributions(seed):
    params, x = data(seed)
    engine = engine_for(SPEC)
    for joint in (engine.filter_joint(params, x).marginals, engine.smooth_joint(params, x).marginals):
        j = np.asarray(joint)
        assert (j >= -1e-7).all()
        np.testing.assert_allclose(j.sum(-1), 1.0, atol=1e-5)
    for per_var in (engine.filter(params, x).marginals, engine.smooth(params, x).marginals):
        for p in per_var.values():
            np.testing.assert_allclose(np.asarray(p).sum(-1), 1.0, atol=1e-5)


@SETTINGS
@given(seed=st.integers(0, 10_000), pad=st.sampled_from([1, 5]))  # each padded length compiles 3 programs
def test_padded_steps_change_nothing(seed, pad):
    params, x = data(seed, b=2, t=6)
    engine = engine_for(SPEC)
    garbage = np.random.default_rng(seed).normal(size=(2, pad, x.shape[-1])).astype(np.float32)
    padded = np.concatenate([x, garbage], axis=1)
    lengths = np.array([6, 6])
    a, b = engine.filter_joint(params, x), engine.filter_joint(params, padded, lengths)
    np.testing.assert_allclose(np.asarray(a.log_likelihood), np.asarray(b.log_likelihood), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(a.marginals), np.asarray(b.marginals)[:, :6], atol=1e-6)
    np.testing.assert_allclose(np.asarray(engine.smooth_joint(params, x).marginals),
                               np.asarray(engine.smooth_joint(params, padded, lengths).marginals)[:, :6], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(engine.viterbi(params, x).states),
                                  np.asarray(engine.viterbi(params, padded, lengths).states)[:, :6])


@SETTINGS
@given(seed=st.integers(0, 10_000), step=st.integers(1, 7))
def test_fully_missing_step_applies_the_transition_only(seed, step):
    params, x = data(seed, b=1, t=8, holes=0.0)
    x[0, step] = np.nan
    engine = engine_for(SPEC)
    filt = np.asarray(engine.filter_joint(params, x).marginals)[0]
    from reference import dense_model

    _, _, trans = dense_model(SPEC, params)  # the chain renormalised over allowed states
    predicted = filt[step - 1] @ trans
    np.testing.assert_allclose(filt[step], predicted / predicted.sum(), atol=1e-5)


@SETTINGS
@given(seed=st.integers(0, 10_000))
def test_missing_metric_equals_spec_without_it(seed):
    """A NaN metric is marginalised exactly: same as a spec whose group never had that metric."""
    spec = ModelSpec("g", (Variable("A", ("x", "y", "z"), ("A",), "a"),),
                     (ObservationGroup("g", ("m1", "m2", "m3"), ("A",), "full"),))
    params = random_params(spec, seed)
    _, x, _ = sample(spec, params, 2, 7, seed=seed)
    x[..., 1] = np.nan
    reduced = ModelSpec("g2", spec.variables, (ObservationGroup("g", ("m1", "m3"), ("A",), "full"),))
    g = params.observations[0]
    keep = np.array([0, 2])
    from qsr_kinematics.params import Gaussian, Params

    rparams = Params(params.initial, params.transitions,
                     (Gaussian(np.asarray(g.mean)[:, keep], np.asarray(g.cov)[:, keep][:, :, keep]),))
    a = engine_for(spec).filter_joint(params, x)
    b = engine_for(reduced).filter_joint(rparams, x[..., keep])
    np.testing.assert_allclose(np.asarray(a.log_likelihood), np.asarray(b.log_likelihood), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(a.marginals), np.asarray(b.marginals), atol=1e-5)


def test_independent_preset_is_three_independent_hmms():
    """The ablation runs through the same engine: its posteriors equal three single-chain HMMs'."""
    spec = independent_hmms()
    params = random_params(spec, 4)
    rng = np.random.default_rng(0)
    x = rng.normal(0.8, 0.6, size=(3, 12, 5)).astype(np.float32)
    x[rng.random(x.shape) < 0.1] = np.nan
    lengths = np.array([12, 9, 5])
    engine = engine_for(spec)
    filt = engine.filter(params, x, lengths)
    smooth = engine.smooth(params, x, lengths)
    from qsr_kinematics.params import Params

    total = 0.0
    for v, var in enumerate(spec.variables):
        single = ModelSpec(var.name, (Variable(var.name, var.labels, (var.name,), var.label_column),),
                           (ObservationGroup("m", spec.observations[v].metrics, (var.name,), "full"),),
                           initial="independent")
        p1 = Params((params.initial[v],), (params.transitions[v],), (params.observations[v],))
        e1 = engine_for(single)
        f1 = e1.filter(p1, x, lengths)
        total = total + np.asarray(f1.log_likelihood)
        for b, n in enumerate(lengths):
            np.testing.assert_allclose(np.asarray(filt.marginals[var.name])[b, :n],
                                       np.asarray(f1.marginals[var.name])[b, :n], atol=2e-5)
            np.testing.assert_allclose(np.asarray(smooth.marginals[var.name])[b, :n],
                                       np.asarray(e1.smooth(p1, x, lengths).marginals[var.name])[b, :n], atol=2e-5)
    np.testing.assert_allclose(np.asarray(filt.log_likelihood), total, rtol=1e-5)
