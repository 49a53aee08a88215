"""The functional core: pure functions that trace under jit, vmap and grad, never recompile for new occlusion
patterns, and an online filter as init / step / reset over a state pytree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from specs import ALL_SMALL
from test_extremes import TRAP, trap_data, trap_params

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import (
    OnlineFilter,
    engine_for,
    filter,
    log_likelihood,
    online_init,
    online_reset,
    online_step,
    smooth,
    viterbi,
)
from qsr_kinematics.inference.functional import _filter
from qsr_kinematics.model_io import Model
from qsr_kinematics.sampling import random_params, sample

SPEC = ALL_SMALL[0]


def _data(seed=0, b=3, t=10):
    params = random_params(SPEC, seed)
    _, x, _ = sample(SPEC, params, b, t, seed=seed + 1)
    x[np.random.default_rng(seed).random(x.shape) < 0.2] = np.nan
    return params, x


def test_functions_trace_under_jit_and_vmap():
    params, x = _data()
    engine = engine_for(SPEC)
    eager = filter(engine, params, x)
    jitted = jax.jit(lambda p, m: filter(engine, p, m))(params, jnp.asarray(x))
    for name in SPEC.variable_names:
        np.testing.assert_allclose(np.asarray(jitted.marginals[name]), np.asarray(eager.marginals[name]), atol=1e-6)
    # vmap over a leading axis of sequences-of-batches: the same as one call on the concatenated batch
    stacked = jnp.asarray(x).reshape(3, 1, *x.shape[1:])
    per = jax.vmap(lambda m: log_likelihood(engine, params, m))(stacked)[:, 0]
    np.testing.assert_allclose(np.asarray(per), np.asarray(eager.log_likelihood), rtol=1e-6)
    sm = jax.jit(lambda m: smooth(engine, params, m).marginals["R"])(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(sm), np.asarray(smooth(engine, params, x).marginals["R"]), atol=1e-6)
    path = jax.jit(lambda m: viterbi(engine, params, m).states)(jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(path), np.asarray(viterbi(engine, params, x).states))


def _mean_shift_loglik(engine, params, x):
    def f(delta):
        obs = params.observations[0]
        p = params._replace(observations=(obs._replace(mean=obs.mean + delta),) + params.observations[1:])
        return jnp.sum(log_likelihood(engine, p, x))
    return f


def test_gradient_matches_finite_differences_on_typical_and_underflowing_data():
    engine = engine_for(SPEC)
    params, x = _data(2, b=2, t=8)
    params = jax.tree.map(jnp.asarray, params)
    f = _mean_shift_loglik(engine, params, x)
    delta = jnp.zeros_like(params.observations[0].mean)
    g = np.asarray(jax.grad(f)(delta))
    eps = 1e-2
    for idx in [(0, 0, 0), (1, 1, 1), (2, 0, 1)]:
        e = np.zeros(delta.shape, np.float32)
        e[idx] = eps
        fd = (float(f(delta + e)) - float(f(delta - e))) / (2 * eps)
        np.testing.assert_allclose(g[idx], fd, rtol=2e-2, atol=2e-2)
    # the trap: the fast pass underflows; the gradient of the log-space pass is finite and right
    trap = engine_for(TRAP)
    tparams = jax.tree.map(jnp.asarray, trap_params())
    tx = trap_data()
    tf = _mean_shift_loglik(trap, tparams, tx)
    d0 = jnp.zeros((2, 1))
    tg = np.asarray(jax.grad(tf)(d0))
    assert np.isfinite(tg).all()
    for i in range(2):
        e = np.zeros((2, 1), np.float32)
        e[i, 0] = eps
        fd = (float(tf(d0 + e)) - float(tf(d0 - e))) / (2 * eps)
        np.testing.assert_allclose(tg[i, 0], fd, rtol=2e-2, atol=0.5)


def test_new_missingness_patterns_never_recompile():
    params, x = _data(3)
    engine = engine_for(SPEC)
    filter(engine, params, x)
    before = _filter._cache_size()
    rng = np.random.default_rng(7)
    for _ in range(4):
        y = x.copy()
        y[rng.random(y.shape) < 0.4] = np.nan  # a fresh set of patterns each time
        filter(engine, params, y)
    assert _filter._cache_size() == before


def test_online_init_step_reset_and_active_pairs():
    params, x = _data(4, b=3, t=12)
    engine = engine_for(SPEC)
    tables = engine.tables(params, pattern_tables=True)
    batch = filter(engine, params, x)
    state = online_init(engine, tables, 3)
    step = jax.jit(lambda s, m, a: online_step(engine, tables, s, m, a))
    # pair 2 appears only at step 4: inactive before, then its own first step
    late = filter(engine, params, x[2:3, 4:])
    for t in range(12):
        active = jnp.asarray([True, True, t >= 4])
        state, out = step(state, jnp.asarray(x[:, t]), active)
        for name in SPEC.variable_names:
            np.testing.assert_allclose(np.asarray(out.marginals[name][:2]),
                                       np.asarray(batch.marginals[name][:2, t]), atol=1e-5)
            if t < 4:
                assert np.isnan(np.asarray(out.marginals[name][2])).all()
                assert int(out.labels[name][2]) == -1
            else:
                np.testing.assert_allclose(np.asarray(out.marginals[name][2]),
                                           np.asarray(late.marginals[name][0, t - 4]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(state.steps), [12, 12, 8])
    # resetting pair 0 alone: its next step equals a fresh filter's first step; pair 1 goes on
    state = online_reset(engine, tables, state, jnp.asarray([True, False, False]))
    state, out = online_step(engine, tables, state, x[:, 0])
    np.testing.assert_allclose(np.asarray(out.marginals["R"][0]), np.asarray(batch.marginals["R"][0, 0]), atol=1e-5)
    assert int(state.steps[0]) == 1 and int(state.steps[1]) == 13


def test_online_errors_name_the_shape():
    model = Model(SPEC, random_params(SPEC, 0))
    f = OnlineFilter(model, 2)
    with pytest.raises(QSRKError, match=r"metrics: expected shape \[2, 3\]"):
        f.step(np.zeros((3, 3)))
    with pytest.raises(QSRKError, match=r"active: expected a bool mask of shape \[2\]"):
        f.step(np.zeros((2, 3)), active=[True])
    with pytest.raises(QSRKError, match="indices must be in 0..1"):
        f.reset([5])
    f.reset([1])  # a list of pair indices is accepted
    out = f.step(np.zeros((2, 3)), active=[True, False])
    assert out.labels["rcc"][1] == "" and np.isnan(out.marginals["R"][1]).all()


def test_labels_and_lengths_are_checked_when_concrete():
    params, x = _data()
    engine = engine_for(SPEC)
    with pytest.raises(QSRKError, match="lengths"):
        filter(engine, params, x, lengths=np.array([0, 3, 3]))
    with pytest.raises(QSRKError, match="labels: variable R takes indices -1..2"):
        filter(engine, params, x, labels=np.full(x.shape[:2] + (3,), 7, np.int32))
