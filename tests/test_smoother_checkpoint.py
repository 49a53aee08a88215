"""The checkpointed smoother (messages.smooth_pass, issue #14): with several chunks of time, a partial last
one included, it equals the dense float64 brute-force reference, in the linear pass and in the log-space
fallback, and on a long occluded recording."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from specs import ALL_SMALL
from test_extremes import TRAP, dense, trap_data, trap_params

from qsr_kinematics.inference import engine_for, messages, smooth
from qsr_kinematics.inference.functional import _smooth, check_inputs
from qsr_kinematics.sampling import random_params, sample

# T = 50 in chunks of 7: seven full chunks and a last one of a single step
T, CHUNK = 50, 7


def chunked_smooth(engine, params, x, lengths=None, labels=None, joint=False, chunk=CHUNK):
    """functional.smooth with the checkpoint chunk forced (the public function picks it from the shapes)."""
    m, n, lab = check_inputs(engine, x, lengths, labels)
    return _smooth(engine, params, m, n, lab, joint, chunk)


def _data(spec, seed, b=3):
    params = random_params(spec, seed)
    _, x, _ = sample(spec, params, b, T, seed=seed + 100)
    rng = np.random.default_rng(seed)
    x[rng.random(x.shape) < 0.3] = np.nan
    x[0, 10:17] = np.nan  # a fully occluded stretch across a chunk boundary (steps 13 | 14)
    lengths = np.array([T, 23, 35][:b])  # 23 ends inside chunk 3 (21..27), 35 with chunk 4 (28..34)
    # clamp the second variable at random steps (its transitions have no zeros: never impossible)
    labels = np.full((b, T, len(spec.sizes)), -1, np.int32)
    clamp = rng.random((b, T)) < 0.25
    labels[..., 1] = np.where(clamp, rng.integers(0, spec.sizes[1], size=(b, T)), -1)
    return params, x, lengths, labels


def test_chunk_length_choice():
    assert messages.smooth_chunk_length(120, 1000, 675) == 120  # the short-sequence path: one chunk
    c = messages.smooth_chunk_length(1_000_000, 1, 675)
    assert 900 <= c <= 1100 and -(-1_000_000 // c) * c - 1_000_000 < -(-1_000_000 // c)
    assert messages.smooth_chunk_length(200_000, 1000, 675) * 1000 * 675 * 4 <= messages.CHUNK_BYTES


# the state-zeros spec's data take the log-space pass (a reachable state's prediction falls below UNDERFLOW,
# in one chunk as in several): its chunked log-space pass with the state mask and N(z) is checked here
@pytest.mark.parametrize("spec,seed,log_space", [(ALL_SMALL[0], 1, False), (ALL_SMALL[5], 2, True),
                                                 (ALL_SMALL[6], 3, False)], ids=["full", "zeros", "three-parents"])
def test_chunked_smoother_matches_brute_force(spec, seed, log_space):
    params, x, lengths, labels = _data(spec, seed)
    engine = engine_for(spec)
    joint = chunked_smooth(engine, params, x, lengths, labels, joint=True)
    per_var = chunked_smooth(engine, params, x, lengths, labels)
    one_chunk = smooth(engine, params, x, lengths, labels)
    assert bool(joint.log_space) == bool(per_var.log_space) == bool(one_chunk.log_space) == log_space
    states, init, trans = ref.dense_model(spec, params)
    for b in range(x.shape[0]):
        n = lengths[b]
        ll = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
        lik, _, gamma = ref.forward_backward(init, trans, ll + ref.clamp_log_evidence(states, labels[b, :n]))
        np.testing.assert_allclose(np.asarray(joint.marginals[b, :n]), gamma, atol=1e-5)
        np.testing.assert_allclose(float(joint.log_likelihood[b]), lik, rtol=1e-5)
        np.testing.assert_allclose(float(per_var.log_likelihood[b]), lik, rtol=1e-5)
        for name, expect in zip(spec.variable_names, engine.variable_marginals(gamma), strict=True):
            np.testing.assert_allclose(np.asarray(per_var.marginals[name][b, :n]), expect, atol=1e-5)
    for name in spec.variable_names:  # and the same as one chunk (nothing recomputed), padding steps too
        np.testing.assert_allclose(np.asarray(per_var.marginals[name]), np.asarray(one_chunk.marginals[name]),
                                   atol=2e-6)


@pytest.mark.parametrize("chunk", [1, 4, 5])
def test_chunked_underflow_takes_the_log_space_pass(chunk):
    """The trap chain (test_extremes): y's probability falls below float32's range in the first chunks; the
    linear pass must flag it (under = True) and the chunked log-space pass give the float64 answer."""
    params, x = trap_params(), trap_data()  # T = 26: chunks of 4 and 5 leave a partial last one
    (lik, _, gamma), _ = dense(TRAP, params, x)
    engine = engine_for(TRAP)
    sm = chunked_smooth(engine, params, x, joint=True, chunk=chunk)
    assert bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-5)
    np.testing.assert_allclose(float(sm.log_likelihood[0]), lik, rtol=1e-5)
    per_var = chunked_smooth(engine, params, x, chunk=chunk)
    assert bool(per_var.log_space)
    np.testing.assert_allclose(np.asarray(per_var.marginals["A"][0]), gamma, atol=1e-5)


def test_chunked_linear_pass_with_exact_zeros_tracks_support():
    """The trap chain's exact zero makes the linear pass track the support; data at y's mean keep every
    reachable prediction in range (x is re-entered from y), so the chunked linear pass is used and exact."""
    params = trap_params()
    x = np.full((1, 26, 1), 10.0, np.float32)
    (lik, _, gamma), _ = dense(TRAP, params, x)
    sm = chunked_smooth(engine_for(TRAP), params, x, joint=True, chunk=4)
    assert not bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-6)
    np.testing.assert_allclose(float(sm.log_likelihood[0]), lik, rtol=1e-5)


def test_chunked_smoother_confined_by_exact_zeros():
    """beta underflows where alpha has its mass (test_extremes): detected in the backward steps of a chunk."""
    params = trap_params(initial=(1.0, 0.0))
    x = np.full((1, 30, 1), 10.0, np.float32)
    (lik, _, gamma), _ = dense(TRAP, params, x)
    sm = chunked_smooth(engine_for(TRAP), params, x, joint=True, chunk=4)
    assert bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-6)
    np.testing.assert_allclose(float(sm.log_likelihood[0]), lik, rtol=1e-5)


def test_chunked_smoother_gradient_equals_one_chunk():
    spec = ALL_SMALL[0]
    params, x, lengths, labels = _data(spec, 4)
    engine = engine_for(spec)
    m, n, lab = check_inputs(engine, x, lengths, labels)
    weights = jnp.asarray(np.random.default_rng(0).random((x.shape[0], T, spec.sizes[0])), jnp.float32)

    def loss(delta, chunk):
        obs = params.observations[0]
        p = params._replace(observations=(obs._replace(mean=obs.mean + delta),) + params.observations[1:])
        out = _smooth(engine, p, m, n, lab, False, chunk)
        return jnp.sum(out.marginals["R"] * weights) + jnp.sum(out.log_likelihood)

    zero = jnp.zeros_like(params.observations[0].mean)
    g_chunked = jax.grad(loss)(zero, CHUNK)
    g_one = jax.grad(loss)(zero, None)
    assert np.isfinite(np.asarray(g_chunked)).all() and np.abs(np.asarray(g_one)).max() > 0
    np.testing.assert_allclose(np.asarray(g_chunked), np.asarray(g_one), rtol=1e-4, atol=1e-4)


def test_long_occluded_recording_smoothed_in_chunks_matches_float64(monkeypatch):
    """T = 100,000 with 30 % of the metrics missing, B = 1, checkpointed in chunks of about sqrt(T) (forced:
    this small spec's [T, K] would fit one chunk), against float64 scaled forward-backward."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 5)
    _, x, _ = sample(spec, params, 1, 100_000, seed=9)
    x[np.random.default_rng(0).random(x.shape) < 0.3] = np.nan
    engine = engine_for(spec)
    monkeypatch.setattr(messages, "SMOOTH_BYTES", 0)
    chunk = messages.smooth_chunk_length(100_000, 1, engine.num_states)
    assert 300 <= chunk <= 320
    sm = chunked_smooth(engine, params, x, joint=True, chunk=chunk)
    states, init, trans = ref.dense_model(spec, params)
    lik, _, gamma = ref.forward_backward(init, trans, ref.emission_loglik(spec, params, states,
                                                                          x[0].astype(np.float64)))
    assert not bool(sm.log_space)
    np.testing.assert_allclose(float(sm.log_likelihood[0]), lik, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-4)
