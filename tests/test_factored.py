"""The factored transition plans: correct against the dense product, and never dense for the presets."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from specs import ALL_SMALL, scaling_benchmark

from qsr_kinematics.inference import engine_for
from qsr_kinematics.inference.factored import (
    first_argmax,
    make_plan,
    make_schedule,
    max_product,
    merged_einsum,
    previous_state,
    stage_factors,
    sum_product,
)
from qsr_kinematics.params import transition_shape
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import independent_hmms, qsrnet


@pytest.mark.parametrize("spec", [qsrnet(), independent_hmms()], ids=lambda s: s.name)
def test_presets_never_form_a_dense_transition(spec):
    k = spec.num_states
    engine = engine_for(spec)
    for plan, schedule in ((engine.forward_plan, engine.forward_schedule),
                           (engine.backward_plan, engine.backward_schedule)):
        sizes = dict(plan.sizes)
        largest = max(int(np.prod([sizes[a] for a in st.factor_axes])) for st in plan.stages if st.factors)
        assert largest <= 64 * k < k * k  # e.g. qsrnet: the 27 x 25 x 25 block
        assert plan.cost() < k * k / 10  # multiply-adds per step and sequence, against K^2 for a dense matrix
        assert schedule.transposes == 0  # every contraction is a plain batched matmul in the carry layout
    if spec.name == "qsrnet":
        assert [set(st.eliminate) for st in engine.forward_plan.stages] == [{"p0", "p2"}, {"p1"}]


def _dense(spec, transitions):
    states = list(itertools.product(*[range(n) for n in spec.sizes]))
    parents = [[spec.index(p) for p in var.parents] for var in spec.variables]
    out = np.ones((len(states), len(states)))
    for i, z in enumerate(states):
        for j, z2 in enumerate(states):
            for v in range(len(states[0])):
                out[i, j] *= transitions[v][tuple(z[u] for u in parents[v]) + (z2[v],)]
    return out


@pytest.mark.parametrize("spec", ALL_SMALL, ids=lambda s: s.name)
@pytest.mark.parametrize("fuse", [True, False])
def test_messages_equal_the_dense_product(spec, fuse):
    rng = np.random.default_rng(0)
    transitions = []
    for v in range(len(spec.variables)):
        a = rng.random(transition_shape(spec, v))
        transitions.append((a / a.sum(-1, keepdims=True)).astype(np.float32))
    dense = _dense(spec, transitions)
    k, sizes = spec.num_states, spec.sizes
    msg = rng.random((3, k)).astype(np.float32)
    for direction, expect in (("forward", msg @ dense), ("backward", msg @ dense.T)):
        plan = make_plan(spec, direction, fuse)
        carry = ("a",) + plan.state_axes  # the batch-major layout, [B, n_1, ..., n_V]
        schedule = make_schedule(plan, carry)
        factors = stage_factors(plan, spec, tuple(map(jnp.asarray, transitions)), schedule=schedule)
        out = sum_product(plan, schedule, factors, jnp.asarray(msg.reshape((3,) + sizes)))
        np.testing.assert_allclose(np.asarray(out).reshape(3, k), expect, rtol=2e-5, atol=1e-7)
    plan = make_plan(spec, "forward", fuse)
    log_msg = np.log(rng.random((3, k))).astype(np.float32)
    best, stage_pointers = max_product(plan, stage_factors(plan, spec, tuple(map(jnp.asarray, transitions)), log=True),
                                       jnp.asarray(log_msg.T.reshape(sizes + (3,))))  # batch last
    pointer = previous_state(plan, stage_pointers, jnp.broadcast_to(jnp.arange(k), (3, k)))
    full = log_msg[:, :, None] + np.log(dense)[None]
    np.testing.assert_allclose(np.asarray(best).reshape(k, 3).T, full.max(1), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(pointer).reshape(3, k), full.argmax(1))


def test_first_argmax_is_argmax_with_ties_and_impossible_rows():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 3, size=(40, 7, 25)).astype(np.float32)  # many ties: the first maximum wins
    x[3] = -np.inf  # a row without a possible state: index 0, as argmax
    x[5, :, 4:] = -np.inf
    fn = jax.jit(lambda a: first_argmax(a, jnp.max(a, axis=-1)))
    np.testing.assert_array_equal(np.asarray(fn(jnp.asarray(x))), np.argmax(x, axis=-1))
    middle = jax.jit(lambda a: first_argmax(a, jnp.max(a, axis=1), axis=1))  # the axis Viterbi reduces
    np.testing.assert_array_equal(np.asarray(middle(jnp.asarray(x))), np.argmax(x, axis=1))
    x[7, 2, 9] = np.nan  # out of range never comes back
    assert 0 <= int(fn(jnp.asarray(x))[7, 2]) < 25


def test_random_params_follow_the_spec():
    spec = ALL_SMALL[5]
    params = random_params(spec, 0)
    assert float(np.asarray(params.transitions[0])[0, :, 2].max()) == 0.0  # R' = PP impossible from R = DC


@pytest.mark.parametrize("spec", [*ALL_SMALL, qsrnet(), scaling_benchmark().build_spec("contact")],
                         ids=lambda s: s.name)
@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_the_elimination_order_is_the_cheapest_of_every_order(spec, direction):
    from qsr_kinematics.inference.factored import _order_cost, elimination_order, factor_axes

    nvar = len(spec.variables)
    sizes = {f"p{v}": n for v, n in enumerate(spec.sizes)} | {f"n{v}": n for v, n in enumerate(spec.sizes)}
    state = tuple(f"{'p' if direction == 'forward' else 'n'}{v}" for v in range(nvar))
    f_axes = {v: factor_axes(spec, v) for v in range(nvar)}
    order = elimination_order(state, f_axes, sizes)
    assert sorted(order) == sorted(state)
    brute = min(_order_cost(state, perm, f_axes, sizes) for perm in itertools.permutations(state))
    assert _order_cost(state, order, f_axes, sizes) == brute
    if spec.name == "qsrnet-contact" and direction == "backward":
        # the greedy order (cheapest stage first: C') costs 3.6x more before fusion, 9x after
        assert brute == 101_250 and make_plan(spec, direction).cost() == 95_175


@pytest.mark.parametrize("subscripts,shapes", [
    ("qrdb,qRDrd->qRDb", [(3, 2, 4, 5), (3, 6, 7, 2, 4)]),  # the R (x) D block: (r, d) and (R, D) merge
    ("Qq,qRDb->QRDb", [(4, 3), (3, 2, 5, 6)]),              # the Q stage: (R, D, b) merges
    ("abcd,bc->ad", [(2, 3, 4, 5), (3, 4)]),                # a run contracted away
    ("acb,cb->a", [(2, 3, 4), (3, 4)]),
    ("ab,ba->ab", [(2, 3), (3, 2)]),                        # nothing to merge: plain einsum
    ("abc,cd->abd", [(2, 3, 4), (4, 5)]),
    ("aabc,bc->a", [(3, 3, 4, 5), (4, 5)]),                # a diagonal: left to jnp.einsum
])
def test_merged_einsum_is_the_einsum_and_so_is_its_vjp(subscripts, shapes):
    rng = np.random.default_rng(0)
    ops = [jnp.asarray(rng.normal(size=s), jnp.float32) for s in shapes]
    out = merged_einsum(subscripts, *ops)
    np.testing.assert_allclose(out, np.einsum(subscripts, *[np.asarray(o, np.float64) for o in ops]),
                               rtol=1e-5, atol=1e-5)
    ct = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
    ours = jax.vjp(lambda *xs: merged_einsum(subscripts, *xs), *ops)[1](ct)
    plain = jax.vjp(lambda *xs: jnp.einsum(subscripts, *xs), *ops)[1](ct)
    for a, b in zip(ours, plain, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
