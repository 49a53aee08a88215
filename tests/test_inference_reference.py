"""The engine against the dense float64 brute-force reference, on random small specs and on qsrnet."""

import numpy as np
import pytest
import reference as ref
from specs import ALL_SMALL

from qsr_kinematics.inference import engine_for
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import independent_hmms, qsrnet


def _data(spec, seed, b=4, t=9):
    params = random_params(spec, seed)
    gen = spec if not _shared_metrics(spec) else None
    if gen is not None:
        _, x, _ = sample(spec, params, b, t, seed=seed + 100)
    else:
        x = np.random.default_rng(seed).normal(0.5, 0.5, size=(b, t, len(spec.metric_columns))).astype(np.float32)
    rng = np.random.default_rng(seed + 7)
    holes = rng.random(x.shape) < 0.2
    x[holes] = np.nan
    x[0, 3, :] = np.nan  # a fully missing step
    lengths = np.array([t, t - 3, 1, t - 1][:b])
    return params, x, lengths


def _shared_metrics(spec):
    cols = [m for g in spec.observations for m in g.metrics]
    return len(cols) != len(set(cols))


CASES = [(s, i) for i, s in enumerate(ALL_SMALL)] + [(qsrnet(), 11), (independent_hmms(), 12)]


@pytest.mark.parametrize("spec,seed", CASES, ids=[f"{s.name}-{i}" for s, i in CASES])
def test_engine_matches_brute_force(spec, seed):
    params, x, lengths = _data(spec, seed)
    engine = engine_for(spec)
    filt = engine.filter_joint(params, x, lengths)
    smooth = np.asarray(engine.smooth_joint(params, x, lengths).marginals)
    filt_vars = engine.filter(params, x, lengths).marginals
    smooth_vars = engine.smooth(params, x, lengths).marginals
    for joint, per_var in ((np.asarray(filt.marginals), filt_vars), (smooth, smooth_vars)):
        for name, reduced in zip(spec.variable_names, engine.variable_marginals(joint), strict=True):
            np.testing.assert_allclose(np.asarray(per_var[name]), np.asarray(reduced), atol=1e-5)
    vit = engine.viterbi(params, x, lengths)
    path = np.asarray(vit.states)
    np.testing.assert_array_equal(np.stack([vit.labels[n] for n in spec.variable_names], -1),
                                  np.asarray(engine.unravel(path)))
    loglik = np.asarray(engine.log_likelihood(params, x, lengths))
    states, init, trans = ref.dense_model(spec, params)
    for b in range(x.shape[0]):
        n = lengths[b]
        ll = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
        lik, alpha, gamma = ref.forward_backward(init, trans, ll)
        np.testing.assert_allclose(loglik[b], lik, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(float(filt.log_likelihood[b]), lik, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(np.asarray(filt.marginals[b, :n]), alpha, atol=1e-4)
        np.testing.assert_allclose(smooth[b, :n], gamma, atol=1e-4)
        best_path, best_lp = ref.viterbi(init, trans, ll)
        # ties aside, the engine's path must be optimal: its log-probability equals the maximum
        np.testing.assert_allclose(ref.path_log_prob(init, trans, ll, path[b, :n]), best_lp, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(float(vit.log_probability[b]), best_lp, rtol=1e-5, atol=1e-3)


def test_emissions_match_reference_with_missing_patterns():
    spec = qsrnet()
    params, x, lengths = _data(spec, 3, b=2, t=6)
    engine = engine_for(spec)
    le = np.asarray(engine.emission_log_likelihoods(params, x, lengths))
    import itertools

    states = list(itertools.product(*[range(n) for n in spec.sizes]))
    for b in range(2):
        n = lengths[b]
        expect = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
        np.testing.assert_allclose(le[b, :n], expect, rtol=1e-4, atol=2e-3)


def test_emissions_of_one_sequence_equal_a_batch_and_keep_no_broadcast_weights():
    """At B < F (features) the batch-last Gaussian scores transpose phi @ W instead of broadcasting W over T
    (the filter's and smoother's peak at B = 1 was 22x the emission output, issue #14): both forms agree, and
    the B = 1 program's temporaries stay near its output size."""
    import jax
    import jax.numpy as jnp

    spec = qsrnet()
    params, x, _ = _data(spec, 4, b=32, t=40)
    engine = engine_for(spec)
    batch = np.asarray(engine.emission_log_likelihoods(params, x))
    for b in (0, 1, 3):
        np.testing.assert_allclose(np.asarray(engine.emission_log_likelihoods(params, x[b:b + 1]))[0], batch[b],
                                   rtol=1e-4, atol=2e-3)  # float32 quadratic forms, as above
    compiled = jax.jit(lambda p, m: engine.emissions(engine.tables(p), m)).lower(
        params, jax.ShapeDtypeStruct((4000, 1, 5), jnp.float32)).compile()
    memory = compiled.memory_analysis()
    assert memory.temp_size_in_bytes < 3 * memory.output_size_in_bytes  # was 22x


def test_long_sequence_is_finite_and_correct():
    """T = 100000: normalised messages stay finite and agree with the float64 reference."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 5)
    _, x, _ = sample(spec, params, 1, 100_000, seed=9)
    engine = engine_for(spec)
    filt = engine.filter_joint(params, x)
    states, init, trans = ref.dense_model(spec, params)
    ll = ref.emission_loglik(spec, params, states, x[0].astype(np.float64))
    lik, alpha, _ = ref.forward_backward(init, trans, ll)
    assert np.isfinite(np.asarray(filt.marginals)).all()
    np.testing.assert_allclose(float(filt.log_likelihood[0]), lik, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(filt.marginals[0, -50:]), alpha[-50:], atol=1e-4)
    smooth = np.asarray(engine.smooth_joint(params, x).marginals)
    assert np.isfinite(smooth).all()
    np.testing.assert_allclose(smooth.sum(-1), 1.0, atol=1e-4)


def test_underflowing_step_falls_back_to_log_space():
    """An observation far from every reachable state must not give NaN (scaled likelihoods underflow)."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 2)
    engine = engine_for(spec)
    x = np.full((1, 5, 3), np.nan, dtype=np.float32)
    x[0, :, 0] = [0.1, 0.1, 40.0, 0.1, 0.1]  # 40 m: hundreds of nats below the mode of any state
    x[0, :, 1] = 0.5
    filt = engine.filter_joint(params, x)
    assert np.isfinite(np.asarray(filt.marginals)).all()
    states, init, trans = ref.dense_model(spec, params)
    ll = ref.emission_loglik(spec, params, states, x[0].astype(np.float64))
    lik, alpha, _ = ref.forward_backward(init, trans, ll)
    np.testing.assert_allclose(float(filt.log_likelihood[0]), lik, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(filt.marginals[0]), alpha, atol=1e-4)


def test_clamped_labels_are_evidence():
    """labels clamp variables: log p(m, clamped labels) and the conditioned marginals match brute force."""
    spec = ALL_SMALL[0]
    params, x, lengths = _data(spec, 21, b=2, t=7)
    rng = np.random.default_rng(3)
    labels = np.where(rng.random((2, 7, 3)) < 0.4, rng.integers(0, 2, size=(2, 7, 3)), -1).astype(np.int32)
    engine = engine_for(spec)
    loglik = np.asarray(engine.log_likelihood(params, x, lengths, labels=labels))
    smooth = np.asarray(engine.smooth_joint(params, x, lengths, labels=labels).marginals)
    path = np.asarray(engine.viterbi(params, x, lengths, labels=labels).states)
    states, init, trans = ref.dense_model(spec, params)
    for b in range(2):
        n = lengths[b]
        ll = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
        evidence = ref.clamp_log_evidence(states, labels[b, :n])
        lik, _, gamma = ref.forward_backward(init, trans, ll + evidence)
        np.testing.assert_allclose(loglik[b], lik, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(smooth[b, :n], gamma, atol=1e-4)
        assert np.isfinite(evidence[np.arange(n), path[b, :n]]).all()
