"""The engine at the extremes long, occluded recordings reach, against the dense float64 reference.

Each case here was wrong or failed before the log-space-throughout pass (see issue #12): a state whose
probability falls below float32's range and can only be re-entered from itself, a smoother confined by exact
zeros, clamps onto such a state, long recordings with missing metrics, and renormalised state zeros.
"""

import numpy as np
import pytest
import reference as ref
from specs import ALL_SMALL, small_dbn

from qsr_kinematics.inference import OnlineFilter, engine_for, filter, log_likelihood, smooth, viterbi
from qsr_kinematics.model_io import Model
from qsr_kinematics.params import Gaussian, Params
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, TransitionZero, Variable, qsrnet

# A two-state chain: y can never be entered from x, so once y's probability underflows it is gone for good
# in float32 unless the messages are kept in log space.
TRAP = ModelSpec("trap", (Variable("A", ("x", "y"), ("A",), "a"),),
                 (ObservationGroup("g", ("m1",), ("A",), "diag"),),
                 transition_zeros=(TransitionZero("A", "y", {"A": "x"}),))


def trap_params(initial=(0.5, 0.5)):
    return Params((np.asarray(initial, np.float32),), (np.array([[1.0, 0.0], [0.1, 0.9]], np.float32),),
                  (Gaussian(np.array([[0.0], [10.0]], np.float32), np.array([[1.0], [1.0]], np.float32)),))


def trap_data():
    """Six steps at x's mean (y drops by 50 nats each: e^-300 < float32's range), then 20 at y's mean."""
    x = np.concatenate([np.zeros(6), np.full(20, 10.0)]).astype(np.float32)
    return x.reshape(1, -1, 1)


def dense(spec, params, x, clamp=None):
    states, init, trans = ref.dense_model(spec, params)
    ll = ref.emission_loglik(spec, params, states, x[0].astype(np.float64))
    if clamp is not None:
        with np.errstate(divide="ignore"):
            ll = ll + np.log(clamp)
    return ref.log_forward_backward(init, trans, ll), ref.viterbi(init, trans, ll)


def test_a_state_below_float32_range_is_not_lost():
    params, x = trap_params(), trap_data()
    (lik, alpha, gamma), (path, best) = dense(TRAP, params, x)
    engine = engine_for(TRAP)
    filt = filter(engine, params, x, joint=True)
    assert bool(filt.log_space)  # the fast pass detects the loss and the log-space pass is taken
    np.testing.assert_allclose(float(filt.log_likelihood[0]), lik, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(filt.marginals[0]), alpha, atol=1e-5)
    sm = smooth(engine, params, x, joint=True)
    assert bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-5)
    vit = viterbi(engine, params, x)
    np.testing.assert_array_equal(np.asarray(vit.states[0]), path)
    np.testing.assert_allclose(float(vit.log_probability[0]), best, rtol=1e-5)
    # the old fast path (renormalised linear messages) was off by about a thousand nats here
    assert abs(lik - float(np.sum(-0.5 * (x[0, 6:, 0] - 0.0) ** 2))) > 500


def test_clamping_a_later_step_to_the_lost_state_is_finite():
    params, x = trap_params(), trap_data()
    labels = np.full((1, x.shape[1], 1), -1, np.int32)
    labels[0, 10] = 1  # y at step 10
    clamp = np.ones((x.shape[1], 2))
    clamp[10, 0] = 0.0
    (lik, _, gamma), _ = dense(TRAP, params, x, clamp)
    engine = engine_for(TRAP)
    got = float(log_likelihood(engine, params, x, labels=labels)[0])
    assert np.isfinite(got)
    np.testing.assert_allclose(got, lik, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(smooth(engine, params, x, labels=labels, joint=True).marginals[0]), gamma,
                               atol=1e-5)


def test_smoother_confined_by_exact_zeros_is_not_nan():
    """A zero initial entry and a structural zero confine the chain to x; data contradict x by 50 nats a
    step. beta underflows exactly where alpha has its mass: the smoother must still return p(x) = 1."""
    params = trap_params(initial=(1.0, 0.0))
    x = np.full((1, 30, 1), 10.0, np.float32)
    (lik, alpha, gamma), _ = dense(TRAP, params, x)
    engine = engine_for(TRAP)
    sm = smooth(engine, params, x, joint=True)
    assert np.isfinite(np.asarray(sm.marginals)).all()
    assert bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-6)
    np.testing.assert_allclose(float(sm.log_likelihood[0]), lik, rtol=1e-5)


# Three states, no exact zero: w is entered with probability 1e-20 only, and y with 1e-12 from x.
COMEBACK = ModelSpec("comeback", (Variable("A", ("x", "y", "w"), ("A",), "a"),),
                     (ObservationGroup("g", ("m1",), ("A",), "diag"),))


def test_a_tiny_normaliser_beside_a_tiny_prediction_stays_fast_and_exact():
    """A step whose normaliser is about 1e-12 (an observation at y, predicted 1e-12) while w's prediction is
    1e-20, and then w explains the data: the prediction that matters is s_t p(w) = 1e-32 before
    normalisation. The linear pass runs the predict on unnormalised messages scaled by 2^100 (messages
    _linear_step), so it neither flushes that product nor needs the log-space pass here; without the scale a
    test on s_t p(w) would have sent this data to the slower pass, and one on p(w) would not have seen flushed
    products."""
    trans = np.array([[1.0, 1e-12, 1e-20], [0.1, 0.9, 1e-20], [0.1, 0.1, 0.8]], np.float32)
    params = Params((np.array([1.0, 1e-30, 1e-30], np.float32),), (trans,),
                    (Gaussian(np.array([[0.0], [10.0], [20.0]], np.float32), np.ones((3, 1), np.float32)),))
    x = np.concatenate([np.zeros(6), [10.0], np.full(5, 20.0)]).astype(np.float32).reshape(1, -1, 1)
    (lik, alpha, gamma), _ = dense(COMEBACK, params, x)
    assert alpha[6, 1] > 0.99 and alpha[-1, 2] > 0.99  # y takes over at the jump, then w comes back
    engine = engine_for(COMEBACK)
    filt = filter(engine, params, x, joint=True)
    assert not bool(filt.log_space)
    np.testing.assert_allclose(float(filt.log_likelihood[0]), lik, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(filt.marginals[0]), alpha, atol=1e-5)
    sm = smooth(engine, params, x, joint=True)
    assert not bool(sm.log_space)
    np.testing.assert_allclose(np.asarray(sm.marginals[0]), gamma, atol=1e-5)


def test_online_filter_takes_its_log_space_step_and_stays_exact():
    params, x = trap_params(), trap_data()
    (lik, alpha, _), _ = dense(TRAP, params, x)
    online = OnlineFilter(Model(TRAP, params), num_pairs=1)
    total, used = 0.0, []
    for t in range(x.shape[1]):
        out = online.step(x[:, t])
        total += float(out.log_likelihood[0])
        used.append(bool(out.log_space))
        np.testing.assert_allclose(out.marginals["A"][0], alpha[t], atol=1e-5)
    np.testing.assert_allclose(total, lik, rtol=1e-5)
    assert any(used) and not all(used)  # log space only where the linear step could lose mass


def test_an_outlier_metric_keeps_the_log_space_pass_exact():
    """One glitch of 1e4 in a unit-scale metric (|log p(m | z)| ~ 1e9) sends the call to the log-space pass;
    there the float32 sum log prior + e_t kept nothing of the prior's differences (ULP(1e9) = 64): filtered
    marginals summed to 3, the smoother's backward messages and Viterbi's comparisons lost the same bits.
    Every pass now takes e_t's maximum out first. Against a float64 recursion over the engine's own float32
    emissions (what float32 can represent of a 1e9-nat step), the clean sequence beside it too."""
    spec = small_dbn("full", zeros=True)
    params = random_params(spec, 1)
    engine = engine_for(spec)
    _, x, _ = sample(spec, params, 2, 8, seed=2)
    x[0, 4, 1] = 1e4
    le = np.asarray(engine.emission_log_likelihoods(params, x), np.float64)
    states, init, trans = ref.dense_model(spec, params)
    filt = filter(engine, params, x, joint=True)
    sm = smooth(engine, params, x, joint=True)
    vit = viterbi(engine, params, x)
    assert bool(filt.log_space) and bool(sm.log_space)
    online = OnlineFilter(Model(spec, params), num_pairs=2)
    steps = [online.step(x[:, t]) for t in range(x.shape[1])]
    assert steps[4].log_space
    r_of_state = np.array([z[0] for z in states])
    for b in range(2):
        lik, alpha, gamma = ref.log_forward_backward(init, trans, le[b])
        path, best = ref.viterbi(init, trans, le[b])
        np.testing.assert_allclose(float(filt.log_likelihood[b]), lik, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(filt.marginals[b]), alpha, atol=1e-5)
        np.testing.assert_allclose(np.asarray(sm.marginals[b]), gamma, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(vit.states[b]), path)
        np.testing.assert_allclose(float(vit.log_probability[b]), best, rtol=1e-6)
        alpha_r = np.stack([np.bincount(r_of_state, weights=a, minlength=3) for a in alpha])
        np.testing.assert_allclose(np.stack([s.marginals["R"][b] for s in steps]), alpha_r, atol=1e-5)
        np.testing.assert_allclose(sum(float(s.log_likelihood[b]) for s in steps), lik, rtol=1e-6)


@pytest.mark.parametrize("spec", [ALL_SMALL[5]], ids=["state-zeros"])
def test_state_zeros_online_steps_add_up_to_the_batch_likelihood(spec):
    """With state zeros the chain is renormalised over allowed states (what `sample` draws): the online
    filter's per-step log-likelihoods sum to the batch log-likelihood, and both equal the reference."""
    params = random_params(spec, 3)
    _, x, _ = sample(spec, params, 3, 12, seed=4)
    engine = engine_for(spec)
    batch = np.asarray(log_likelihood(engine, params, x))
    online = OnlineFilter(Model(spec, params), num_pairs=3)
    steps = sum(np.asarray(online.step(x[:, t]).log_likelihood, np.float64) for t in range(12))
    np.testing.assert_allclose(steps, batch, rtol=1e-5)
    states, init, trans = ref.dense_model(spec, params)
    for b in range(3):
        lik, _, _ = ref.forward_backward(init, trans, ref.emission_loglik(spec, params, states, x[b].astype(float)))
        np.testing.assert_allclose(batch[b], lik, rtol=1e-5)


def test_long_occluded_recording_matches_float64_reference():
    """T = 100,000 with 2 % of the metrics missing, in every pattern: exact against float64."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 5)
    _, x, _ = sample(spec, params, 1, 100_000, seed=9)
    x[np.random.default_rng(0).random(x.shape) < 0.02] = np.nan
    engine = engine_for(spec)
    filt = filter(engine, params, x, joint=True)
    states, init, trans = ref.dense_model(spec, params)
    lik, alpha, gamma = ref.forward_backward(init, trans, ref.emission_loglik(spec, params, states,
                                                                              x[0].astype(np.float64)))
    np.testing.assert_allclose(float(filt.log_likelihood[0]), lik, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(filt.marginals[0, -100:]), alpha[-100:], atol=1e-4)
    sm = np.asarray(smooth(engine, params, x, joint=True).marginals[0])
    np.testing.assert_allclose(sm[::997], gamma[::997], atol=1e-4)


def test_qsrnet_long_occluded_recording_runs_in_bounded_memory():
    """The 675-state preset on one recording of T = 100,000 steps with 2 % NaN metrics (before: ~125 GB of
    emissions per missingness pattern). Checked against its own first 2,000 steps (filtering is causal)."""
    spec = qsrnet()
    params = random_params(spec, 1)
    _, x, _ = sample(spec, params, 1, 100_000, seed=2)
    x[np.random.default_rng(1).random(x.shape) < 0.02] = np.nan
    engine = engine_for(spec)
    full = filter(engine, params, x)
    head = filter(engine, params, x[:, :2000])
    assert np.isfinite(float(full.log_likelihood[0]))
    for name in spec.variable_names:
        np.testing.assert_allclose(np.asarray(full.marginals[name][0, :2000]), np.asarray(head.marginals[name][0]),
                                   atol=1e-5)
