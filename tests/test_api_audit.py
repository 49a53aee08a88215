"""Audit of the public array API: float64 (jax_enable_x64) runs, the online filter at an impossible step and its
value checks, dtype checks of the batch functions, vmap of the fast-or-log choice, and the online filter
against the batch filter with missing metrics, clamps, a reset and many pairs."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from specs import ALL_SMALL, KIND_SPECS
from test_extremes import TRAP, trap_data, trap_params

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import (
    engine_for,
    filter,
    log_likelihood,
    online_init,
    online_reset,
    online_step,
    smooth,
    viterbi,
)
from qsr_kinematics.sampling import random_params, sample

TESTS = Path(__file__).resolve().parent

# Run in a fresh process: jax_enable_x64 is process-wide. Every scan-based function used to fail there with
# "scan body function carry input and carry output must have equal types" (float32 carries built with
# hard-coded dtypes or jnp.eye's float64 default), even with the float32 parameters random_params gives.
X64_HEADER = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1])
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import reference as ref
    from specs import ALL_SMALL, KIND_SPECS
    from qsr_kinematics.inference import engine_for, filter, log_likelihood, smooth, viterbi
    from qsr_kinematics.sampling import random_params, sample
""")

X64_SCRIPT = X64_HEADER + textwrap.dedent("""
    # 1. float32 parameters under x64 run (they used to raise) and float64 parameters run in float64,
    #    matching the dense float64 reference far below float32's resolution
    spec = ALL_SMALL[5]  # full covariance, transition and state zeros
    params = random_params(spec, 1)
    _, x, _ = sample(spec, params, 2, 6, seed=3)
    x[np.random.default_rng(0).random(x.shape) < 0.3] = np.nan
    lengths = np.array([6, 4])
    eng = engine_for(spec)
    filter(eng, params, x, lengths), smooth(eng, params, x, lengths), viterbi(eng, params, x, lengths)
    p64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
    ll = np.asarray(log_likelihood(eng, p64, x, lengths))
    sm = smooth(eng, p64, x, lengths)
    vit = viterbi(eng, p64, x, lengths)
    joint_smooth = smooth(eng, p64, x, lengths, joint=True).marginals
    joint_filter = filter(eng, p64, x, lengths, joint=True).marginals
    assert joint_filter.dtype == np.float64
    np.testing.assert_allclose(np.asarray(joint_filter).sum(-1), 1.0, atol=1e-12)
    assert ll.dtype == np.float64 and np.asarray(sm.marginals["R"]).dtype == np.float64
    states, init, trans = ref.dense_model(spec, params)
    for b in range(2):
        n = lengths[b]
        le = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
        lik, _, gamma = ref.forward_backward(init, trans, le)
        assert abs(ll[b] - lik) < 1e-8 * abs(lik) + 1e-8, (ll[b], lik)
        for v, name in enumerate(spec.variable_names):
            want = np.stack([gamma[:, [z[v] == i for z in states]].sum(axis=1) for i in range(spec.sizes[v])], -1)
            assert np.abs(np.asarray(sm.marginals[name])[b, :n] - want).max() < 1e-8
        _, best = ref.viterbi(init, trans, le)
        assert abs(float(vit.log_probability[b]) - best) < 1e-8 * abs(best) + 1e-8
        assert np.abs(np.asarray(joint_smooth)[b, :n] - gamma).max() < 1e-8
    print("ok")
""")

X64_GRADIENT_SCRIPT = X64_HEADER + textwrap.dedent("""
    # 2. grad of the log-likelihood against central differences in float64, per observation group (every
    #    kind: Student-t, mixture, two thresholds, one with outliers) and for the CPTs, along a random
    #    direction scaled by each entry, with missing metrics, a fully missing step, padding and clamps
    spec = KIND_SPECS[2]
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), random_params(spec, 11))
    _, x, _ = sample(spec, random_params(spec, 11), 3, 7, seed=21)
    rng = np.random.default_rng(1)
    x[rng.random(x.shape) < 0.3] = np.nan
    x[1, 2] = np.nan
    lengths = np.array([7, 5, 1])
    labels = np.where(rng.random(x.shape[:2] + (3,)) < 0.3, 0, -1).astype(np.int32)
    eng = engine_for(spec)
    parts = [("observations", g) for g in range(len(spec.observations))] + [("transitions", None)]
    for lab in (labels,):
        f = jax.jit(lambda p: jnp.sum(log_likelihood(eng, p, x, lengths, lab)))
        grad = jax.grad(f)(params)
        for field, g in parts:
            sub = getattr(params, field) if g is None else getattr(params, field)[g]
            gsub = getattr(grad, field) if g is None else getattr(grad, field)[g]
            leaves, tree = jax.tree.flatten(sub)
            # relative steps on the nonzero entries (exact zeros stay zero: structural); a threshold's
            # boundaries are fixed by the spec (not fitted) but still differentiable
            d = [np.asarray(a) * rng.normal(size=np.shape(a)) for a in leaves]
            if field == "transitions":
                d = [np.where(np.asarray(a) > 1e-3, di, 0.0) for a, di in zip(leaves, d)]
            analytic = sum(float(np.sum(np.asarray(gl) * di)) for gl, di in zip(jax.tree.leaves(gsub), d))

            def at(eps):
                moved = jax.tree.unflatten(tree, [a + eps * di for a, di in zip(leaves, d)])
                if g is None:
                    return float(f(params._replace(transitions=moved)))
                obs = list(params.observations)
                obs[g] = moved
                return float(f(params._replace(observations=tuple(obs))))

            eps = 1e-6
            fd = (at(eps) - at(-eps)) / (2 * eps)
            assert np.isfinite(analytic)
            assert abs(fd - analytic) <= 1e-5 * max(1.0, abs(fd)), (field, g, lab is None, analytic, fd)
    print("ok")
""")


def _run_x64(script):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", script, str(TESTS)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-3000:]


def test_x64_runs_and_gradients_of_every_kind_match_the_float64_references():
    # one process for both (each start imports JAX and compiles the specs again)
    _run_x64(X64_SCRIPT.replace('print("ok")', "") + X64_GRADIENT_SCRIPT.replace(X64_HEADER, ""))


def test_online_step_survives_a_step_no_state_explains():
    """A finite metric far enough out that every state's log-density is -inf (float32 overflow): the batch
    filter reports log p = -inf and goes on; the online step used to return NaN marginals there and then
    -inf / 0 for ever after (its shift max_z e_t was -inf, so e_t - shift was NaN). Now it treats the step as
    carrying no information (the transition only) and later steps are those of the batch filter on the same
    data with that step missing."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 1)
    _, x, _ = sample(spec, params, 2, 5, seed=2)
    engine = engine_for(spec)
    y = x.copy()
    y[0, 2, 0] = 1e19
    # beyond MAX_MAGNITUDE concrete metrics are refused (last test); traced ones, as here, cannot be checked
    assert not np.isfinite(np.asarray(jax.jit(lambda m: engine.emission_log_likelihoods(params, m))(y))[0, 2]).any()
    assert np.isneginf(np.asarray(jax.jit(lambda m: log_likelihood(engine, params, m))(y))[0])
    missing = x.copy()
    missing[0, 2] = np.nan
    reference = filter(engine, params, missing)
    tables = engine.tables(params, pattern_tables=True)
    state = online_init(engine, tables, 2)
    step = jax.jit(lambda s, m: online_step(engine, tables, s, m))
    for t in range(5):
        state, out = step(state, jnp.asarray(y[:, t]))
        ll = np.asarray(out.log_likelihood)
        assert np.isneginf(ll[0]) if t == 2 else np.isfinite(ll).all()
        for name in spec.variable_names:
            got = np.asarray(out.marginals[name])
            assert np.isfinite(got).all()
            np.testing.assert_allclose(got.sum(-1), 1.0, atol=1e-5)
            np.testing.assert_allclose(got, np.asarray(reference.marginals[name][:, t]), atol=1e-5)


def test_online_step_checks_values_when_concrete():
    spec = ALL_SMALL[0]
    params = random_params(spec, 1)
    engine = engine_for(spec)
    state = online_init(engine, params, 2)
    zeros, free = np.zeros((2, 3), np.float32), np.full((2, 3), -1, np.int32)
    with pytest.raises(QSRKError, match="metrics: contains inf"):
        online_step(engine, params, state, np.array([[np.inf, 0, 0], [0, 0, 0]], np.float32))
    for bad, shown in ((7, "7"), (-5, "-5")):
        lab = free.copy()
        lab[0, 0] = bad
        with pytest.raises(QSRKError, match=rf"labels: variable R takes indices -1..2, got {shown}"):
            online_step(engine, params, state, zeros, labels=lab)
    with pytest.raises(QSRKError, match="labels: expected integers"):
        online_step(engine, params, state, zeros, labels=np.where(free < 0, -1.0, 0.7))
    # valid clamps pass, also traced (values cannot be checked there)
    lab = free.copy()
    lab[1, 1] = 2
    _, out = jax.jit(lambda s, m, q: online_step(engine, params, s, m, labels=q))(state, zeros, lab)
    np.testing.assert_allclose(np.asarray(out.marginals["Q"][1]), [0.0, 0.0, 1.0], atol=1e-6)


def test_the_array_api_names_the_argument_it_refuses():
    """Each raised an error of numpy or JAX that named no argument (an AttributeError for the spec passed as
    the engine, a scan's carry mismatch for integer params, a ufunc error for text lengths, a reshape for an
    online state of another spec) or took the value silently (active 0.5 as True, a complex metric's real
    part); emission_log_likelihoods scored padded steps as data."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 1)
    engine = engine_for(spec)
    _, x, _ = sample(spec, params, 2, 6, seed=2)
    int_initial = params._replace(initial=(np.asarray(params.initial[0]).round().astype(np.int32),))
    state = online_init(engine, params, 2)
    cases = [
        (lambda: filter(spec, params, x), "engine: expected an Engine"),
        (lambda: filter(engine, int_initial, x), r"params.initial\[0\]: expected float32 \(or float64\) values, got int32"),
        (lambda: smooth(engine, params, x, np.array(["6", "3"])), "lengths: expected \\[2\\] integers in 1..6, got <U1"),
        (lambda: online_step(engine, params, state, np.zeros((2, 3), complex)), "metrics: expected real numbers"),
        (lambda: online_step(engine, params, state, np.zeros((2, 3)), np.array([0.5, 0.0])),
         "active: expected a bool mask of shape \\[2\\], got float64"),
        (lambda: online_step(engine, params, state._replace(log_prior=np.zeros((2, 5), np.float32)), np.zeros((2, 3))),
         "state.log_prior: expected shape"),
        (lambda: sample(spec, params, 2.5, 4), "sample: num_sequences: expected an integer >= 1, got 2.5"),
        (lambda: random_params(spec, -1), "random_params: seed: expected an integer >= 0, got -1"),
        (lambda: random_params("qsrnet"), "random_params: spec: expected a ModelSpec"),
    ]
    for call, message in cases:
        with pytest.raises(QSRKError, match=message):
            call()
    le = np.asarray(engine.emission_log_likelihoods(params, x, np.array([6, 3])))
    assert (le[1, 3:] == 0).all() and (le[1, :3] != 0).any() and (le[0] != 0).any()


@pytest.mark.parametrize("bad", [np.full((1, 4, 3), "a"), np.zeros((1, 4, 3), np.complex64) + 1j,
                                 [[[0.0, 0.0, 0.0]], [[0.0, 0.0]]]], ids=["text", "complex", "ragged"])
def test_batch_functions_reject_metrics_that_are_not_real_numbers(bad):
    """A complex array used to be cast with a warning (its imaginary part dropped, a finite result); text and
    ragged lists raised numpy's ValueError instead of a QSRKError naming the field."""
    spec = ALL_SMALL[0]
    engine = engine_for(spec)
    with pytest.raises(QSRKError, match="metrics: expected real numbers"):
        log_likelihood(engine, random_params(spec, 0), bad)


def test_vmap_over_batches_needing_either_pass_equals_each_call():
    """Under vmap the fast-or-log `cond` is a select: a batch whose fast pass underflows (the trap) beside a
    typical one gives what each gives alone, for every function and for the gradient."""
    engine, params = engine_for(TRAP), trap_params()
    batches = jnp.asarray(np.stack([trap_data(), np.full_like(trap_data(), 5.0)]))  # underflows, or not
    calls = {"log_likelihood": lambda m: log_likelihood(engine, params, m),
             "filter": lambda m: filter(engine, params, m),
             "smooth_joint": lambda m: smooth(engine, params, m, joint=True),
             "viterbi": lambda m: viterbi(engine, params, m)}
    for name, call in calls.items():
        together = jax.vmap(call)(batches)
        for i in range(2):
            alone = call(batches[i])
            for a, b in zip(jax.tree.leaves(together), jax.tree.leaves(alone), strict=True):
                np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), atol=1e-5, err_msg=name)
    assert bool(filter(engine, params, batches[0]).log_space) and not bool(filter(engine, params, batches[1]).log_space)

    def total(delta, m):
        obs = params.observations[0]
        p = params._replace(observations=(obs._replace(mean=obs.mean + delta),))
        return jnp.sum(log_likelihood(engine, p, m))

    grads = jax.vmap(jax.grad(total), in_axes=(None, 0))(jnp.zeros((2, 1)), batches)
    for i in range(2):
        np.testing.assert_allclose(np.asarray(grads[i]), np.asarray(jax.grad(total)(jnp.zeros((2, 1)), batches[i])),
                                   rtol=1e-5, atol=1e-6)
    assert np.isfinite(np.asarray(grads)).all()


def test_online_equals_batch_with_clamps_missing_metrics_a_reset_and_many_pairs():
    """200 pairs of the every-kind spec, 30 % missing metrics, one pair never observed, 20 % clamped labels,
    jitted; half the pairs reset at step 6 equal a batch filter started there; per-step log-likelihoods add
    up to the batch log-likelihood."""
    spec = KIND_SPECS[2]
    params = random_params(spec, 1)
    pairs, steps = 200, 12
    _, x, _ = sample(spec, params, pairs, steps, seed=2)
    rng = np.random.default_rng(0)
    x[rng.random(x.shape) < 0.3] = np.nan
    x[5] = np.nan
    labels = np.where(rng.random((pairs, steps, 3)) < 0.2, rng.integers(0, 2, (pairs, steps, 3)), -1).astype(np.int32)
    engine = engine_for(spec)
    tables = engine.tables(params, pattern_tables=True)
    batch = filter(engine, params, x, labels=labels)
    late = filter(engine, params, x[:, 6:], labels=labels[:, 6:])
    reset = np.arange(pairs) % 2 == 0
    step = jax.jit(lambda s, m, q: online_step(engine, tables, s, m, None, q))
    state, total = online_init(engine, tables, pairs), np.zeros(pairs)
    for t in range(steps):
        if t == 6:
            state = online_reset(engine, tables, state, jnp.asarray(reset))
        state, out = step(state, jnp.asarray(x[:, t]), jnp.asarray(labels[:, t]))
        if t < 6:
            total += np.asarray(out.log_likelihood, np.float64)
        for name in spec.variable_names:
            got = np.asarray(out.marginals[name])
            want = np.asarray(batch.marginals[name][:, t])
            if t >= 6:
                want = np.where(reset[:, None], np.asarray(late.marginals[name][:, t - 6]), want)
            np.testing.assert_allclose(got, want, atol=2e-5)
    head = np.asarray(filter(engine, params, x[:, :6], labels=labels[:, :6]).log_likelihood, np.float64)
    np.testing.assert_allclose(total, head, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("value", [1e16, -1e37])
def test_metrics_beyond_the_tables_bound_are_refused_not_scored_as_impossible(value):
    # beyond MAX_MAGNITUDE float32 squares overflow: the filter gave NaN marginals with a finite log-likelihood
    spec = ALL_SMALL[0]
    eng = engine_for(spec)
    params = random_params(spec, 0)
    x = np.zeros((1, 4, len(eng.metric_columns)), np.float32)
    x[0, 2, 0] = value
    with pytest.raises(QSRKError, match=r"metrics: expected \|value\| <= 1e\+15"):
        filter(eng, params, x)
    state = online_init(eng, params, 1)
    with pytest.raises(QSRKError, match=r"expected \|value\| <= 1e\+15"):
        online_step(eng, params, state, x[0, 2:3])


def test_viterbi_log_probability_of_a_long_recording_matches_float64():
    """T = 1e5 steps with 30 % of the steps unseen: the path's log-probability against the float64 dense
    Viterbi. Its per-step maxima used to be added up one float32 step at a time (7e-6 relative off here)."""
    import reference as ref

    spec = ALL_SMALL[5]
    params = random_params(spec, 1)
    t_len = 100_000
    _, x, _ = sample(spec, params, 1, t_len, seed=4)
    x[0, np.random.default_rng(5).random(t_len) < 0.3] = np.nan
    eng = engine_for(spec)
    out = viterbi(eng, params, x)
    states, init, trans = ref.dense_model(spec, params)
    le = ref.emission_loglik(spec, params, states, x[0].astype(np.float64))
    _, best = ref.viterbi(init, trans, le)
    got = float(out.log_probability[0])
    assert abs(got - best) <= 5e-7 * abs(best), (got, best, (got - best) / abs(best))
    path = np.asarray(out.states[0])
    assert abs(ref.path_log_prob(init, trans, le, path) - best) <= 5e-7 * abs(best)
