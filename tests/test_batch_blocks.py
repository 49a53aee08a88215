"""Large batches run in blocks of sequences (messages.batch_block, functional._in_batch_blocks, issue #14), and
each block with the layout that suits its size (Engine.for_batch): every output of every pass equals the dense
float64 brute force row by row, with a padded last block, ragged lengths, clamped labels and a block that needs
the log-space pass beside blocks that do not."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from specs import ALL_SMALL
from test_extremes import TRAP, dense, trap_data, trap_params

from qsr_kinematics.inference import filter, log_likelihood, messages, smooth, viterbi
from qsr_kinematics.inference.engine import BATCH_LAST_FROM, Engine
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, independent_hmms, qsrnet


def blocked_engine(spec, monkeypatch, block: int) -> Engine:
    """A fresh engine (jit caches key on the engine object) whose batches split into blocks of `block`."""
    engine = Engine(spec, True)
    monkeypatch.setattr(messages, "BATCH_BLOCK_BYTES", 4 * engine.num_states * block)
    monkeypatch.setattr(messages, "VITERBI_BLOCK_BYTES", 4 * max(engine.forward_plan.operand_sizes()) * block)
    return engine


def test_block_size_choice():
    assert messages.batch_block(1000, 675) == 1000  # the benchmark's batch: one block, the unsplit path
    block = messages.batch_block(10_000, 675)
    blocks = -(-10_000 // block)
    assert block * 675 * 4 <= messages.BATCH_BLOCK_BYTES and blocks * block - 10_000 < blocks
    assert messages.batch_block(1, 10**9) == 1
    # Viterbi: qsrnet's largest max-product operand is 27 x 25 x 27 values per sequence: blocks of 112
    assert messages.viterbi_block(1000, Engine(qsrnet(), True).forward_plan) == 112


# R(3) | R, Q; Q(3) | Q; D(5) | D, Q: its fewest-transposes layout is [Q, R, batch, D] (batch axis inside), so
# from BATCH_LAST_FROM sequences on the engine runs its batch-last sibling (Engine.for_batch)
BATCH_INSIDE = ModelSpec(
    "batch-inside",
    (Variable("R", ("DC", "PO", "PP"), ("R", "Q"), "rcc"), Variable("Q", ("-", "0", "+"), ("Q",), "qtc"),
     Variable("D", ("d0", "d1", "d2", "d3", "d4"), ("D", "Q"), "qdc")),
    (ObservationGroup("a", ("m1", "m2"), ("R", "D"), "full"), ObservationGroup("b", ("m3",), ("Q",), "diag")))


def test_layout_for_the_batch_size():
    engine = Engine(BATCH_INSIDE, True)
    assert engine.carry_tokens[-1] != "a" and engine.for_batch(BATCH_LAST_FROM - 1) is engine
    sibling = engine.for_batch(BATCH_LAST_FROM)
    assert sibling.carry_tokens[-1] == "a" and engine.for_batch(1000) is sibling and sibling.for_batch(1000) is sibling
    # the independent-HMM spec's layout has Q's 27 values after the batch axis: it stays as searched
    independent = Engine(independent_hmms(), True)
    assert independent.carry_tokens[-1] != "a" and independent.for_batch(1000) is independent


@pytest.mark.parametrize("spec,b,block", [(ALL_SMALL[0], 7, 3), (BATCH_INSIDE, 7, None), (BATCH_INSIDE, 40, None),
                                          (BATCH_INSIDE, 40, 20)],
                         ids=["blocks-of-3", "batch-inside-layout", "batch-last-sibling", "sibling-in-blocks"])
def test_blocks_and_layouts_match_brute_force(monkeypatch, spec, b, block):
    """Blocks of 3 (the last one padded), or no blocks, with the searched layout (B = 7) or the batch-last
    sibling (B = 40, in one block or two), with ragged lengths and clamped labels."""
    engine = blocked_engine(spec, monkeypatch, block) if block else Engine(spec, True)
    assert messages.batch_block(b, engine.num_states) == messages.viterbi_block(b, engine.forward_plan) == (block or b)
    t_len = 30
    params = random_params(spec, 4)
    _, x, _ = sample(spec, params, b, t_len, seed=11)
    rng = np.random.default_rng(4)
    x[rng.random(x.shape) < 0.3] = np.nan
    lengths = rng.integers(1, t_len + 1, size=b)
    lengths[:2] = (t_len, 1)
    labels = np.full((b, t_len, len(spec.sizes)), -1, np.int32)
    clamp = rng.random((b, t_len)) < 0.2
    labels[..., 1] = np.where(clamp, rng.integers(0, spec.sizes[1], size=(b, t_len)), -1)
    filt = filter(engine, params, x, lengths, labels, joint=True)
    per_var = filter(engine, params, x, lengths, labels)
    sm = smooth(engine, params, x, lengths, labels, joint=True)
    vit = viterbi(engine, params, x, lengths, labels)
    ll = log_likelihood(engine, params, x, lengths, labels)
    assert filt.marginals.shape == (b, t_len, spec.num_states) and vit.states.shape == (b, t_len)
    assert not bool(filt.log_space) and not bool(sm.log_space)
    states, init, trans = ref.dense_model(spec, params)
    for row in range(b):
        n = lengths[row]
        e = ref.emission_loglik(spec, params, states, x[row, :n].astype(np.float64))
        e = e + ref.clamp_log_evidence(states, labels[row, :n])
        lik, _, gamma = ref.forward_backward(init, trans, e)
        alpha = ref.scaled_messages(init, trans, e)[0]
        # rtol 1e-4, atol 5e-4: BATCH_INSIDE's random covariances are narrow (state log-densities down to -1e5,
        # log-likelihoods about 100 in 30 steps): float32 emissions carry about 1e-5 of them, in either layout
        np.testing.assert_allclose(float(ll[row]), lik, rtol=1e-4)
        np.testing.assert_allclose(float(filt.log_likelihood[row]), lik, rtol=1e-4)
        np.testing.assert_allclose(np.asarray(filt.marginals[row, :n]), alpha, atol=5e-4)
        np.testing.assert_allclose(np.asarray(sm.marginals[row, :n]), gamma, atol=5e-4)
        first = np.asarray(per_var.marginals[spec.variables[0].name][row, :n])
        np.testing.assert_allclose(first, alpha.reshape((n,) + spec.sizes).sum(axis=(2, 3)), atol=5e-4)
        path, best = ref.viterbi(init, trans, e)
        np.testing.assert_array_equal(np.asarray(vit.states[row, :n]), path)
        np.testing.assert_allclose(float(vit.log_probability[row]), best, rtol=1e-4)


def test_one_block_in_log_space_beside_linear_blocks(monkeypatch):
    """The trap sequence (a state's mass below float32's range) in the second block of three: the call
    reports the log-space pass, and every row, those of the linear blocks included, is exact."""
    params = trap_params()
    engine = blocked_engine(TRAP, monkeypatch, 2)
    trap = trap_data()[0, :, 0]
    calm = np.random.default_rng(0).normal(0.0, 1.0, (5, trap.size)).astype(np.float32)
    x = np.stack([calm[0], calm[1], calm[2], trap, calm[3], calm[4]])[..., None]
    filt = filter(engine, params, x, joint=True)
    sm = smooth(engine, params, x, joint=True)
    assert bool(filt.log_space) and bool(sm.log_space)
    for row in range(x.shape[0]):
        (lik, alpha, gamma), (path, best) = dense(TRAP, params, x[row:row + 1])
        np.testing.assert_allclose(float(filt.log_likelihood[row]), lik, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(filt.marginals[row]), alpha, atol=1e-5)
        np.testing.assert_allclose(np.asarray(sm.marginals[row]), gamma, atol=1e-5)


def test_gradient_through_blocks_equals_the_unsplit_gradient(monkeypatch):
    """grad of the summed log-likelihood with respect to the Gaussian means, in blocks of 2 or in one call."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 6)
    _, x, _ = sample(spec, params, 5, 20, seed=3)
    x[np.random.default_rng(1).random(x.shape) < 0.3] = np.nan

    def gradient(engine):
        def loss(shift):
            obs = params.observations[0]._replace(mean=params.observations[0].mean + shift)
            return jnp.sum(log_likelihood(engine, params._replace(observations=(obs,) + params.observations[1:]), x))

        return np.asarray(jax.jit(jax.grad(loss))(jnp.zeros_like(params.observations[0].mean)))

    split = gradient(blocked_engine(spec, monkeypatch, 2))
    whole = gradient(blocked_engine(spec, monkeypatch, 100))
    assert np.isfinite(split).all() and np.abs(whole).max() > 0
    np.testing.assert_allclose(split, whole, rtol=1e-4, atol=1e-4)  # float32 sums in another order
