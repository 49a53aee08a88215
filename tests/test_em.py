"""EM: E-step statistics against brute force, monotone log-posterior, full labels = counting, priors."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from specs import ALL_SMALL, KIND_SPECS, small_dbn, three_parents

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import check_inputs, emissions, engine_for, log_likelihood
from qsr_kinematics.learning.em import (
    EMOptions,
    _estep_jit,
    array_source,
    estep,
    expected_moments,
    fit_em,
    mstep,
    prepare_source,
)
from qsr_kinematics.learning.priors import PriorOptions
from qsr_kinematics.learning.supervised import SupervisedOptions, fit_supervised
from qsr_kinematics.params import (
    full_covariance,
    group_config_shape,
    state_zero_mask,
    transition_zero_masks,
    validate_params,
)
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, qsrnet

GENERATIVE = [s for s in ALL_SMALL if s.name != "custom"]  # custom scores no metric twice but has 'contain'


def _data(spec, seed, b=4, t=7, missing=True):
    params = random_params(spec, seed)
    labels, m, _ = sample(spec, params, b, t, seed=seed + 100)
    if missing:
        rng = np.random.default_rng(seed)
        m[rng.random(m.shape) < 0.15] = np.nan
    return params, labels, m


def _brute_stats(spec, params, metrics, lengths, centres, labels=None):
    """Dense float64: log-likelihood, initial counts, transition counts per variable, group pattern sums
    (labels [B, T, V], -1 = free, clamp variables: log 1[z_v = label] is added to the emissions)."""
    states, init, trans = ref.dense_model(spec, params)
    k = len(states)
    sizes = spec.sizes
    parents = [[spec.index(p) for p in var.parents] for var in spec.variables]
    trans_counts = [np.zeros(tuple(sizes[u] for u in pa) + (sizes[v],)) for v, pa in enumerate(parents)]
    init_counts = np.zeros(k)
    groups = [dict() for _ in spec.observations]
    ll_total = 0.0
    cols = spec.metric_columns
    for b in range(metrics.shape[0]):
        x = metrics[b, : lengths[b]].astype(float)
        ll = ref.emission_loglik(spec, params, states, x)
        if labels is not None:
            allowed = np.array([[all(lab[v] < 0 or lab[v] == z[v] for v in range(len(sizes))) for z in states]
                                for lab in labels[b, : lengths[b]]])
            with np.errstate(divide="ignore"):
                ll = ll + np.log(allowed)
        t_len = len(x)
        alpha, beta, c, e, _ = ref.scaled_messages(init, trans, ll)
        ll_total += np.sum(np.log(c) + ll.max(1))
        gamma = alpha * beta
        init_counts += gamma[0]
        for t in range(t_len - 1):
            xi = alpha[t][:, None] * trans * (e[t + 1] * beta[t + 1])[None, :] / c[t + 1]
            for i, j in itertools.product(range(k), range(k)):
                if xi[i, j] == 0:
                    continue
                for v, pa in enumerate(parents):
                    trans_counts[v][tuple(states[i][u] for u in pa) + (states[j][v],)] += xi[i, j]
        for g, group in enumerate(spec.observations):
            given = [spec.index(n) for n in group.given]
            cfg_shape = group_config_shape(spec, g)
            xs = x[:, [cols.index(m) for m in group.metrics]]
            d = xs.shape[1]
            for t in range(t_len):
                obs = ~np.isnan(xs[t])
                p = int(np.sum(obs * 2 ** np.arange(d)))
                if p == 0:
                    continue
                xc = np.where(obs, xs[t] - centres[g], 0.0)
                n0, s1, s2 = groups[g].setdefault(p, (np.zeros(int(np.prod(cfg_shape))), np.zeros((int(
                    np.prod(cfg_shape)), d)), np.zeros((int(np.prod(cfg_shape)), d, d))))
                for i, z in enumerate(states):
                    s = np.ravel_multi_index(tuple(z[u] for u in given), cfg_shape)
                    n0[s] += gamma[t, i]
                    s1[s] += gamma[t, i] * xc
                    s2[s] += gamma[t, i] * np.outer(xc, xc)
    if spec.initial == "joint":
        init_out = [init_counts.reshape(sizes)]
    else:
        full = init_counts.reshape(sizes)
        init_out = [full.sum(axis=tuple(u for u in range(len(sizes)) if u != v)) for v in range(len(sizes))]
    return ll_total, init_out, trans_counts, groups


def _assert_stats_equal(st, brute, rtol=1e-5):
    ll, init_c, trans_c, groups = brute
    assert st.log_likelihood == pytest.approx(ll, rel=1e-5, abs=1e-3)
    # float32 sums of posteriors against a float64 reference: a relative and an absolute slack
    for a, b in zip(st.initial, init_c, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-4)
    for a, b in zip(st.transitions, trans_c, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-4)
    for ours, theirs in zip(st.groups, groups, strict=True):
        assert set(ours) == set(theirs)
        for p in theirs:
            for a, b in zip(ours[p], theirs[p], strict=True):
                np.testing.assert_allclose(a, b, rtol=rtol, atol=5e-4)


@pytest.mark.parametrize("spec", GENERATIVE, ids=lambda s: f"{s.name}-{s.observations[0].covariance}-{s.initial}")
def test_estep_matches_brute_force(spec):
    params, _, m = _data(spec, 3)
    lengths = np.array([7, 5, 2, 7], np.int32)
    src = array_source(m, lengths, batch_size=3)
    prep = prepare_source(spec, src)
    st = estep(spec, params, src, prep.centres, shard=False)
    _assert_stats_equal(st, _brute_stats(spec, params, m, lengths, prep.centres))
    assert st.sequences == 4 and st.steps == int(lengths.sum())


def _with_zero_rows(spec, params, seed):
    """Exact zeros in every CPT outside any structural zero (a fitted model has them): the backward pass
    divides by the prediction only where the filter holds mass."""
    rng = np.random.default_rng(seed)
    trans = []
    for t in params.transitions:
        t = np.array(t, np.float64)
        cut = rng.random(t.shape) < 0.3
        cut &= t < t.max(-1, keepdims=True)  # keep every row proper
        t = np.where(cut, 0.0, t)
        trans.append((t / t.sum(-1, keepdims=True)).astype(np.float32))
    return params._replace(transitions=tuple(trans))


def _no_zeros(params, spec=None):
    """Every transition and initial probability mixed with 10 % uniform over the entries the spec allows (its
    structural zeros stay 0): any label sequence the spec allows is possible and the Dirichlet prior is finite."""
    masks = transition_zero_masks(spec) if spec is not None else [np.ones(np.shape(t)) for t in params.transitions]
    trans = tuple((0.9 * np.asarray(t) + 0.1 * k / k.sum(-1, keepdims=True)).astype(np.float32)
                  for t, k in zip(params.transitions, masks, strict=True))
    allowed = [np.ones(np.shape(p)) for p in params.initial]
    if spec is not None and spec.initial == "joint":
        allowed = [state_zero_mask(spec).reshape(np.shape(params.initial[0]))]
    init = tuple((0.9 * np.asarray(p) + 0.1 * k / k.sum()).astype(np.float32)
                 for p, k in zip(params.initial, allowed, strict=True))
    return params._replace(transitions=trans, initial=init)


def independent_nine():
    """Independent chains R(3), Q(9), D(2), one group per variable: a two-stage plan whose carry puts the batch
    axis before Q (not minor), like the independent-HMM preset's."""
    return ModelSpec(
        "ind9",
        (Variable("R", ("DC", "PO", "PP"), ("R",), "rcc"), Variable("Q", tuple("abcdefghi"), ("Q",), "qtc"),
         Variable("D", ("near", "far"), ("D",), "qdc")),
        (ObservationGroup("a", ("m1", "m2"), ("R",), "full"), ObservationGroup("b", ("m1", "m3"), ("Q",), "diag"),
         ObservationGroup("c", ("m2",), ("D",), "spherical")),
        initial="independent")


@pytest.mark.parametrize("case", ["joint-zeros", "independent", "two-stage", "parentless"])
def test_estep_labels_and_zero_transitions_match_brute_force(case):
    """Clamped labels (semi-supervised evidence), padding, missing metrics, CPTs with exact zeros (sampled
    cases), multi-stage plans and a batch axis that is not minor in the carry (random-data cases)."""
    rng = np.random.default_rng(6)
    b, t = 5, 8
    if case in ("joint-zeros", "independent"):
        spec = small_dbn("full", zeros=True) if case == "joint-zeros" else small_dbn("tied", "independent")
        params = _with_zero_rows(spec, random_params(spec, 5), 5)
        labels, m, _ = sample(spec, params, b, t, seed=106)
    else:  # not generative (a metric scored twice, or 'contain'): any data, any labels (no zero rows)
        spec = independent_nine() if case == "two-stage" else three_parents()
        params = _no_zeros(random_params(spec, 5))
        m = rng.normal(size=(b, t, len(spec.metric_columns))).astype(np.float32)
        labels = np.stack([rng.integers(0, n, size=(b, t)) for n in spec.sizes], axis=-1)
    m[rng.random(m.shape) < 0.15] = np.nan
    labels = np.where(rng.random(labels.shape) < 0.3, labels, -1).astype(np.int32)
    lengths = np.array([8, 3, 1, 8, 6], np.int32)
    src = array_source(m, lengths, labels, batch_size=5)
    prep = prepare_source(spec, src)
    st = estep(spec, params, src, prep.centres, shard=False)
    _assert_stats_equal(st, _brute_stats(spec, params, m, lengths, prep.centres, labels))


def test_estep_with_the_batch_last_sibling_matches_brute_force():
    """A chunk of 20 sequences of a spec whose searched layout has the batch axis inside runs on the
    batch-last sibling (Engine.for_batch): the statistics still equal the dense float64 ones."""
    from test_batch_blocks import BATCH_INSIDE

    from qsr_kinematics.inference.engine import Engine

    assert Engine(BATCH_INSIDE, True).for_batch(20).carry_tokens[-1] == "a"
    params, _, m = _data(BATCH_INSIDE, 8, b=20, t=6)
    lengths = np.random.default_rng(8).integers(1, 7, size=20).astype(np.int32)
    src = array_source(m, lengths, batch_size=20)
    prep = prepare_source(BATCH_INSIDE, src)
    st = estep(BATCH_INSIDE, params, src, prep.centres, shard=False)
    _assert_stats_equal(st, _brute_stats(BATCH_INSIDE, params, m, lengths, prep.centres))


def test_estep_underflowing_step_matches_brute_force():
    """At t = 2 only R = PP explains m1 = 40 m, but the model predicts PP with probability 1e-32: the fast
    pass underflows (flagged), the log-space rerun gives the exact statistics (ratios up to 1e32 inside)."""
    spec = ALL_SMALL[0]  # R(DC, PO, PP) | R, Q; group (m1, m2) | R, D
    params = random_params(spec, 2)
    t_r = np.array(params.transitions[0], np.float64)
    t_r[:2, :, 2] = 1e-32
    t_r[:2, :, :2] /= t_r[:2, :, :2].sum(-1, keepdims=True) / (1 - 1e-32)
    init = np.array(params.initial[0], np.float64)
    init[2] = 1e-32
    init /= init.sum()
    obs = params.observations[0]
    cov = np.array(obs.cov)
    cov[2] *= 1e4  # PP's m1, m2 spread: the only configuration within reach of 40 m
    params = params._replace(transitions=(t_r.astype(np.float32),) + params.transitions[1:],
                             initial=(init.astype(np.float32),),
                             observations=(obs._replace(cov=cov),) + params.observations[1:])
    x = np.full((2, 5, 3), np.nan, dtype=np.float32)
    x[:, :, 0] = [0.1, 0.1, 40.0, 0.1, 0.1]
    x[:, :, 1] = 0.5
    x[1, :, 2] = 0.2
    lengths = np.array([5, 4], np.int32)
    src = array_source(x, lengths)
    prep = prepare_source(spec, src)
    engine = engine_for(spec)
    mp, lp, labels = check_inputs(engine, x, lengths, np.full((2, 5, 3), -1, np.int32))
    patterns = tuple(emissions.present_patterns(np.asarray(mp)[..., i]) for i in engine.group_metric_index)
    fast = _estep_jit(engine)(params, mp, lp, labels, np.ones(2, np.float32), prep.centres, patterns=patterns,
                              robust=False)
    assert bool(fast[-1])
    st = estep(spec, params, src, prep.centres, shard=False)
    # float32 rounds le ~ -3000 nats at the 40 m step by ~2e-4, so posteriors there are good to ~1e-4
    _assert_stats_equal(st, _brute_stats(spec, params, x, lengths, prep.centres), rtol=1e-4)


def test_estep_qsrnet_matches_gradient_and_smoother():
    """The 675-state preset (fused two-CPT stage, then Q), too large for the dense reference: transition counts
    equal T dL/dT by reverse mode through the engine's log-likelihood, initial and group statistics follow
    from the engine's smoothed joint marginals."""
    spec = qsrnet()
    params, _, m = _data(spec, 4, b=3, t=6)
    params = _no_zeros(params)  # reverse mode through the filter needs them (0 * inf)
    lengths = np.array([6, 4, 6], np.int32)
    src = array_source(m, lengths)
    prep = prepare_source(spec, src)
    st = estep(spec, params, src, prep.centres, shard=False)
    engine = engine_for(spec)

    def total_ll(transitions):
        p = params._replace(transitions=transitions)
        return jnp.sum(log_likelihood(engine, p, m, lengths))

    grads = jax.grad(total_ll)(tuple(jnp.asarray(t) for t in params.transitions))
    for ours, t, g in zip(st.transitions, params.transitions, grads, strict=True):
        np.testing.assert_allclose(ours, np.asarray(t) * np.asarray(g), atol=2e-4)
    gamma = np.asarray(engine.smooth_joint(params, m, lengths).marginals, np.float64)  # [B, T, K]
    gamma = gamma * (np.arange(6)[None, :] < lengths[:, None])[..., None]
    init = gamma[:, 0].sum(0).reshape(spec.sizes)
    if spec.initial == "joint":
        np.testing.assert_allclose(st.initial[0], init, atol=2e-4)
    else:
        for v, counts in enumerate(st.initial):
            np.testing.assert_allclose(counts, init.sum(tuple(u for u in range(3) if u != v)), atol=2e-4)
    gamma = gamma.reshape((3, 6) + spec.sizes)
    for g, group in enumerate(spec.observations):
        given = [spec.index(n) for n in group.given]
        gam = gamma.sum(tuple(2 + u for u in range(3) if u not in given)).reshape(3, 6, -1)
        x = m[..., [spec.metric_columns.index(c) for c in group.metrics]].astype(np.float64)
        observed = (np.arange(6)[None, :] < lengths[:, None])[..., None] & ~np.isnan(x)
        xc = np.where(observed, x - prep.centres[g], 0.0)
        pat = observed.astype(int) @ (2 ** np.arange(x.shape[-1]))
        assert set(st.groups[g]) == set(np.unique(pat)) - {0}
        for p, (n, s1, s2) in st.groups[g].items():
            w = gam * (pat == p)[..., None]
            np.testing.assert_allclose(n, w.sum((0, 1)), atol=2e-4)
            np.testing.assert_allclose(s1, np.einsum("bts,btd->sd", w, xc), atol=1e-3)
            np.testing.assert_allclose(s2, np.einsum("bts,btd,bte->sde", w, xc, xc), atol=1e-3)


def test_expected_moments_conditional_gaussian():
    """Missing entries are filled by E[x_m | x_o] and its covariance: compare with explicit formulas."""
    rng = np.random.default_rng(0)
    d = 3
    a = rng.normal(size=(d, d))
    cov = a @ a.T + np.eye(d)
    mean = rng.normal(size=d)
    x = np.array([0.3, np.nan, -1.0])
    o, mi = [0, 2], [1]
    k = cov[np.ix_(mi, o)] @ np.linalg.inv(cov[np.ix_(o, o)])
    xm = mean[mi] + k @ (x[o] - mean[o])
    cm = cov[np.ix_(mi, mi)] - k @ cov[np.ix_(o, mi)]
    full = x.copy()
    full[mi] = xm
    exx = np.outer(full, full)
    exx[np.ix_(mi, mi)] += cm
    xc = np.where(np.isnan(x), 0.0, x)
    p = int(np.sum(~np.isnan(x) * 2 ** np.arange(d)))
    stats = {p: (np.array([2.0]), 2.0 * xc[None], 2.0 * np.outer(xc, xc)[None])}
    n, ex, exx_ours = expected_moments("full", mean[None], cov[None], stats, d)
    np.testing.assert_allclose(n, [2.0])
    np.testing.assert_allclose(ex[0], 2.0 * full, atol=1e-12)
    np.testing.assert_allclose(exx_ours[0], 2.0 * exx, atol=1e-12)
    assert emissions.pattern_members(p, d) == (0, 2)


@pytest.mark.parametrize("seed", range(6))
def test_em_log_posterior_never_decreases(seed):
    spec = GENERATIVE[seed % len(GENERATIVE)]
    _, _, m = _data(spec, seed, b=6, t=12)
    lengths = np.random.default_rng(seed).integers(2, 13, size=6).astype(np.int32)
    src = array_source(m, lengths, batch_size=4)
    init = random_params(spec, seed + 50)  # a different model: EM has to move
    _, hist = fit_em(spec, src, init, EMOptions(max_iters=12, tol=0.0, progress=False))
    lp = np.array(hist["log_posterior"])
    # tol = 0 stops at the first step that gains nothing: near the optimum a float32 dip of the log-likelihood
    # (within the bound asserted below) can do that before iteration 12; that is convergence, not a decrease.
    assert len(lp) == 13 or hist["converged"]
    assert lp[-1] > lp[0] + 1.0
    assert np.all(np.diff(lp) >= -1e-5 * np.abs(lp[:-1]) - 1e-3), np.diff(lp)


def test_em_log_posterior_never_decreases_with_every_kind():
    """A Student-t with dof fitted, a mixture and two thresholds (KIND_SPECS[0]; the other two differ in
    covariance kinds, a fixed dof, outliers and fitted boundaries, and ran the same, 2026-12-25): the
    generalised M-step climbs the log-posterior EM reports (the same priors in both:
    priors.group_log_prior), from a random start."""
    index = 0
    spec = KIND_SPECS[index]
    _, _, m = _data(spec, 40 + index, b=6, t=16)
    src = array_source(m, np.full(6, 16, np.int32), batch_size=6)
    _, hist = fit_em(spec, src, random_params(spec, 60 + index), EMOptions(max_iters=4, tol=0.0, progress=False))
    lp = np.array(hist["log_posterior"])
    assert len(lp) == 5 or hist["converged"]
    assert lp[-1] > lp[0] + 1.0
    assert np.all(np.diff(lp) >= -1e-5 * np.abs(lp[:-1]) - 1e-3), np.diff(lp)


def test_full_labels_reduce_to_counting():
    spec = small_dbn("full")
    params, labels, m = _data(spec, 7, b=8, t=10, missing=False)
    src = array_source(m, None, labels, batch_size=8)
    prior = PriorOptions(pseudo_count=0.5)
    # init without exact zeros: random_params may draw them, and then the labelled paths are impossible
    fitted, hist = fit_em(spec, src, _no_zeros(random_params(spec, 1), spec), EMOptions(max_iters=3, tol=0.0, progress=False,
                                                                       prior=prior))
    sup, _ = fit_supervised(spec, labels, m, np.full(8, 10), SupervisedOptions(pseudo_count=0.5))
    for a, b in zip(fitted.transitions, sup.transitions, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(fitted.initial[0], sup.initial[0], atol=1e-6)
    # Gaussians: the conjugate MAP of the labelled rows, computed here directly
    prep = prepare_source(spec, src)
    g = 0
    group = spec.observations[g]
    given = [spec.index(x) for x in group.given]
    cols = [spec.metric_columns.index(x) for x in group.metrics]
    x = m[..., cols].reshape(-1, len(cols)).astype(float)
    cfg = np.ravel_multi_index(tuple(labels[..., given].reshape(-1, len(given)).T), group_config_shape(spec, g))
    h = prep.hyper[g]
    d = len(cols)
    nu = d + 1 + prior.cov_strength
    psi = (nu + d + 1) * prior.cov_scale * np.diag(h.var0)
    kappa = prior.mean_strength
    for s in range(int(np.prod(group_config_shape(spec, g)))):
        xs = x[cfg == s]
        n = len(xs)
        mun = (kappa * h.mu0 + xs.sum(0)) / (kappa + n)
        xbar = xs.mean(0) if n else h.mu0
        scatter = (xs - xbar).T @ (xs - xbar) + kappa * n / (kappa + n) * np.outer(xbar - h.mu0, xbar - h.mu0)
        cov = (psi + scatter) / (nu + n + d + 2)
        np.testing.assert_allclose(np.asarray(fitted.observations[g].mean).reshape(-1, d)[s], mun, atol=1e-4)
        np.testing.assert_allclose(np.asarray(fitted.observations[g].cov).reshape(-1, d, d)[s], cov, atol=1e-5)
    # the E-step does not depend on the parameters: the log-posterior is flat after one M-step
    lp = np.array(hist["log_posterior"])
    np.testing.assert_allclose(lp[2:], lp[1], rtol=1e-6)
    assert lp[1] > lp[0]


@pytest.mark.parametrize("kind", ["full", "diag", "tied", "spherical"])
def test_priors_keep_degenerate_data_finite(kind):
    """Constant metrics, one state never visited, a metric almost always missing: finite, valid params."""
    spec = small_dbn(kind, zeros=True)
    m = np.zeros((3, 6, len(spec.metric_columns)), np.float32)
    m[..., 0] = 0.5  # constant: zero variance
    m[:, :, 2] = np.nan
    m[0, 0, 2] = 1.0  # one observation of m3
    fitted, hist = fit_em(spec, array_source(m), random_params(spec, 0),
                          EMOptions(max_iters=5, tol=0.0, progress=False))
    validate_params(spec, fitted)
    masks = transition_zero_masks(spec)
    for t, mask in zip(fitted.transitions, masks, strict=True):
        assert np.all(np.asarray(t)[mask == 0] == 0)
    for g, group in enumerate(spec.observations):
        cov = full_covariance(group.covariance, np.asarray(fitted.observations[g].cov),
                              group_config_shape(spec, g), len(group.metrics))
        assert np.all(np.linalg.eigvalsh(np.asarray(cov)) > 0)
    assert np.all(np.isfinite(hist["log_posterior"]))


def test_em_bad_input():
    spec = small_dbn("full")
    _, _, m = _data(spec, 0)
    m[..., 1] = np.nan
    with pytest.raises(QSRKError, match="'m2'.*all NaN"):
        fit_em(spec, array_source(m), random_params(spec, 0), EMOptions(max_iters=1, progress=False))
    _, _, m = _data(spec, 0, t=1)
    with pytest.raises(QSRKError, match="fewer than 2 steps"):
        fit_em(spec, array_source(m), random_params(spec, 0), EMOptions(max_iters=1, progress=False))
    with pytest.raises(QSRKError, match="max_iters"):
        EMOptions(max_iters=-1)
    with pytest.raises(QSRKError, match="pseudo_count"):
        PriorOptions(pseudo_count=0.0)


def test_mstep_is_a_maximiser_of_the_em_objective():
    """Perturbing the M-step's CPTs lowers Q + log prior (the transition part of the EM objective)."""
    spec = small_dbn("full")
    params, _, m = _data(spec, 11, b=5, t=9)
    src = array_source(m)
    prep = prepare_source(spec, src)
    st = estep(spec, params, src, prep.centres, shard=False)
    new = mstep(spec, params, st, prep.hyper, prep.centres, PriorOptions())
    a = PriorOptions().pseudo_count
    rng = np.random.default_rng(0)
    for c, t in zip(st.transitions, new.transitions, strict=True):
        t = np.asarray(t, np.float64)
        best = np.sum((c + a) * np.log(t))
        for _ in range(5):
            p = t * np.exp(0.05 * rng.normal(size=t.shape))
            p /= p.sum(-1, keepdims=True)
            assert np.sum((c + a) * np.log(p)) < best
