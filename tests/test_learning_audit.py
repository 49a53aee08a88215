"""Audit of the learning side: brute-force counts, Dirichlet pseudo-counts in EM, units (scale and offset) for
thresholds with outliers and an observed discrete column, model-file round trips of what a fit returns, and the
QSRKErrors at the edges (shapes, options, configurations without a back-off)."""

import itertools

import jax
import numpy as np
import pytest
from specs import small_dbn

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import engine_for
from qsr_kinematics.learning import fit
from qsr_kinematics.learning.priors import PriorOptions
from qsr_kinematics.learning.supervised import SupervisedOptions, count_statistics, fit_supervised
from qsr_kinematics.model_io import load_model, save_model
from qsr_kinematics.model_set import ModelSet
from qsr_kinematics.params import initial_zero_masks, transition_zero_masks
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, threshold_group


def _labelled(spec, b, t, seed, hide=0.3, missing=0.2):
    """labels [B, T, V] with a share `hide` unlabelled, metrics with a share `missing` NaN, ragged lengths."""
    labels, x, _ = sample(spec, random_params(spec, seed), b, t, seed=seed + 1)
    rng = np.random.default_rng(seed)
    labels = np.where(rng.random(labels.shape) < hide, -1, labels).astype(np.int32)
    x = np.where(rng.random(x.shape) < missing, np.nan, x).astype(np.float32)
    lengths = rng.integers(1, t + 1, size=b)
    lengths[0] = t
    return labels, x, lengths


@pytest.mark.parametrize("initial", ["joint", "independent"])
def test_counts_and_moments_equal_a_brute_force_count(initial):
    """Transitions per factor family, the initial table (a joint one spreads an unlabelled variable evenly)
    and the per-configuration Gaussian moments (complete labelled rows only) against loops over the table."""
    spec = small_dbn("full", initial)
    labels, x, lengths = _labelled(spec, 40, 12, 3)
    init_c, trans_c = count_statistics(spec, labels, lengths)
    for v, var in enumerate(spec.variables):
        par = [spec.index(p) for p in var.parents]
        expect = np.zeros(trans_c[v].shape)
        for b in range(len(lengths)):
            for t in range(1, lengths[b]):
                if labels[b, t, v] >= 0 and all(labels[b, t - 1, p] >= 0 for p in par):
                    expect[tuple(labels[b, t - 1, p] for p in par) + (labels[b, t, v],)] += 1
        np.testing.assert_array_equal(trans_c[v], expect)
    first = labels[:, 0]
    if initial == "joint":
        expect = np.zeros(spec.sizes)
        for f in first:
            if (f < 0).all():
                continue
            combos = list(itertools.product(*[range(n) if f[i] < 0 else [f[i]] for i, n in enumerate(spec.sizes)]))
            for c in combos:
                expect[c] += 1.0 / len(combos)
        np.testing.assert_allclose(init_c[0], expect, atol=1e-12)
    else:
        for v, n in enumerate(spec.sizes):
            np.testing.assert_array_equal(init_c[v], np.bincount(first[first[:, v] >= 0, v], minlength=n))
    a = 0.7
    params, info = fit_supervised(spec, labels, x, lengths, SupervisedOptions(  # (next to) no shrinkage or floor
        pseudo_count=a, mean_strength=1e-12, cov_strength=1e-12, covariance_floor=0.0))
    for v in range(len(spec.variables)):
        np.testing.assert_allclose(params.transitions[v], (trans_c[v] + a) / (trans_c[v] + a).sum(-1, keepdims=True),
                                   atol=1e-6)
    # maximum-likelihood moments of the rows with every group metric and given label (configurations with 2+)
    valid = np.arange(x.shape[1])[None, :] < lengths[:, None]
    for g, group in enumerate(spec.observations):
        cols = [spec.metric_columns.index(m) for m in group.metrics]
        given = [spec.index(u) for u in group.given]
        gp = params.observations[g]
        for cfg in itertools.product(*[range(spec.sizes[u]) for u in given]):
            rows = valid & ~np.isnan(x[..., cols]).any(-1) & (labels[..., given] == np.array(cfg)).all(-1)
            xs = x[rows][:, cols].astype(np.float64)
            assert info["group_counts"][g][cfg] == len(xs)
            if len(xs) < 2:
                continue
            np.testing.assert_allclose(gp.mean[cfg], xs.mean(0), rtol=1e-5, atol=1e-6)
            cov = (xs - xs.mean(0)).T @ (xs - xs.mean(0)) / len(xs)
            got = gp.cov[cfg] if group.covariance == "full" else np.diag(np.atleast_1d(gp.cov[cfg]))
            np.testing.assert_allclose(got, cov if group.covariance == "full" else np.diag(np.diag(cov)),
                                       rtol=1e-4, atol=1e-7)


def test_em_on_full_labels_adds_the_dirichlet_pseudo_counts_to_the_hand_count():
    """Every step labelled: EM's CPTs and joint initial are (N + a) mask / sum of the hand count, with the
    declared transition zeros exactly 0, for a pseudo-count a = 2 (not the default)."""
    spec = small_dbn("full", zeros=True)
    labels, x, _ = sample(spec, random_params(spec, 4), 6, 9, seed=5)
    a = 2.0
    model = fit(spec, (x, np.full(6, 9), labels), "em", init="labels", max_iters=1, progress=False,
                prior=PriorOptions(pseudo_count=a))
    for v, (var, mask) in enumerate(zip(spec.variables, transition_zero_masks(spec), strict=True)):
        par = [spec.index(p) for p in var.parents]
        n = np.zeros(np.shape(model.params.transitions[v]))
        for b, t in itertools.product(range(6), range(1, 9)):
            n[tuple(labels[b, t - 1, p] for p in par) + (labels[b, t, v],)] += 1
        expect = (n + a) * (mask if mask is not None else 1)
        np.testing.assert_allclose(model.params.transitions[v], expect / expect.sum(-1, keepdims=True), atol=2e-6)
    n0 = np.zeros(spec.sizes)
    np.add.at(n0, tuple(labels[:, 0].T), 1.0)
    expect = (n0 + a) * initial_zero_masks(spec)[0]
    np.testing.assert_allclose(model.params.initial[0], expect / expect.sum(), atol=2e-6)


def _visibility_spec(scale=1.0, offset=0.0):
    """R | R, V hidden; V | V, R observed (a discrete column); a Gaussian (m1, m2) | R, V and a noisy threshold
    of m3 | R with two-scale noise, its boundaries in the data's units (x scale + offset)."""
    r = Variable("R", ("near", "mid", "far"), ("R", "V"), "rcc")
    v = Variable("V", ("seen", "unseen"), ("V", "R"), "visibility", observed=True)
    thr = threshold_group(r, "m3", tuple(scale * b + offset for b in (0.4, 1.1)), outliers=True)
    return ModelSpec("vis", (r, v), (ObservationGroup("g", ("m1", "m2"), ("R", "V"), "full"), thr))


def _vis_data(seed=2, b=16, t=40):
    spec = _visibility_spec()
    truth = random_params(spec, seed)
    labels, x, _ = sample(spec, truth, b, t, seed=seed + 1)
    rng = np.random.default_rng(seed)
    x[rng.random(x.shape) < 0.1] = np.nan
    return spec, labels, x, np.full(b, t)


def test_supervised_fit_of_thresholds_with_outliers_and_a_visibility_column_is_unit_free():
    """Metrics x 100 + 7 (and the threshold's boundaries with them): means x 100 + 7, covariances x 1e4,
    sigma and tails x 100, the outlier share and scale and the CPTs unchanged, the same filtered labels."""
    spec, labels, x, lengths = _vis_data()
    f, off = 100.0, 7.0
    spec2 = _visibility_spec(f, off)
    a = fit(spec, (x, lengths, labels)).params
    b = fit(spec2, (x * f + off, lengths, labels)).params
    ga, gb = a.observations[0], b.observations[0]
    np.testing.assert_allclose(gb.mean, f * np.asarray(ga.mean, np.float64) + off, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(gb.cov, f * f * np.asarray(ga.cov, np.float64), rtol=1e-3,
                               atol=1e-5 * f * f * np.abs(ga.cov).max())
    ta, tb = a.observations[1], b.observations[1]
    np.testing.assert_allclose(tb.boundaries, f * np.asarray(ta.boundaries, np.float64) + off, rtol=1e-6)
    for name in ("sigma", "tails"):
        np.testing.assert_allclose(getattr(tb, name), f * np.asarray(getattr(ta, name), np.float64), rtol=2e-3)
    for name in ("outlier_weight", "outlier_scale"):
        np.testing.assert_allclose(getattr(tb, name), getattr(ta, name), rtol=2e-3)
    for p, q in zip(a.transitions, b.transitions, strict=True):
        np.testing.assert_allclose(p, q, atol=1e-6)
    free = labels.copy()
    free[..., 0] = -1  # R hidden, V observed (clamped) as the filter sees it on held-out data
    fa = engine_for(spec).filter(a, x, lengths, labels=free).marginals["R"]
    fb = engine_for(spec2).filter(b, x * f + off, lengths, labels=free).marginals["R"]
    np.testing.assert_array_equal(np.argmax(fa, -1), np.argmax(fb, -1))


def _round_trip(model, path, x, lengths, labels):
    """model saved and loaded: bit-identical parameters and scaling, identical filter marginals, no NaN."""
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(model.params))
    save_model(model, path)
    back = load_model(path)
    for p, q in zip(jax.tree.leaves(model.params), jax.tree.leaves(back.params), strict=True):
        np.testing.assert_array_equal(np.asarray(p), np.asarray(q))
    assert back.info["metric_scaling"] == model.info["metric_scaling"]
    engine = engine_for(model.spec)
    r1 = engine.filter(model.params, x, lengths, labels=labels)
    r2 = engine.filter(back.params, x, lengths, labels=labels)
    np.testing.assert_array_equal(np.asarray(r1.marginals["R"]), np.asarray(r2.marginals["R"]))


def test_a_supervised_fit_and_a_set_round_trip_with_identical_filter_results(tmp_path):
    spec, labels, x, lengths = _vis_data(seed=4, b=6, t=20)
    sup = fit(spec, (x, lengths, labels))
    _round_trip(sup, tmp_path / "sup.npz", x, lengths, labels)
    half = fit(spec, (x[:3], lengths[:3], labels[:3]))
    models = ModelSet("subject", {"a": sup, "b": half})
    save_model(models, tmp_path / "set.npz")
    back = load_model(tmp_path / "set.npz")
    assert isinstance(back, ModelSet) and list(back.models) == ["a", "b"]
    for value in ("a", "b"):
        for p, q in zip(jax.tree.leaves(models.models[value].params), jax.tree.leaves(back.models[value].params),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(p), np.asarray(q))


def test_a_semi_supervised_em_fit_round_trips_with_identical_filter_results(tmp_path):
    spec, labels, x, lengths = _vis_data(seed=4, b=6, t=20)
    semi = labels.copy()
    semi[2:, :, 0] = -1  # R labelled on 2 sequences only, V (observed) everywhere
    em = fit(spec, (x, lengths, semi), "em", init="labels", max_iters=1, progress=False)
    _round_trip(em, tmp_path / "em.npz", x, lengths, semi)


def test_fit_refuses_bad_shapes_and_options_with_qsrkerrors():
    spec = small_dbn("full")
    labels, x, lengths = _labelled(spec, 4, 8, 1, hide=0.0, missing=0.0)
    wide = np.concatenate([x, x[..., :2]], -1)  # 5 metric columns for a spec of 3
    with pytest.raises(QSRKError, match=r"metrics: expected \[sequences, steps, 3\].*got shape \[4, 8, 5\]"):
        fit(spec, (wide, lengths, labels))
    with pytest.raises(QSRKError, match="batch_size: expected an integer >= 1, got 0"):
        fit(spec, (x, lengths, labels), "em", batch_size=0, progress=False)
    with pytest.raises(QSRKError, match="num_samples .* >= 1"):
        fit(spec, (x, lengths, labels), "bayes", init="labels", bayes_samples=0, progress=False)
    for field in ("mean_strength", "cov_strength", "covariance_floor"):
        with pytest.raises(QSRKError, match=f"supervised.{field}: expected a finite number >= 0"):
            SupervisedOptions(**{field: -1.0})


def test_a_configuration_without_rows_or_back_off_is_named():
    """mean_strength 0 (no back-off) and a configuration never labelled: the error names the group, the
    configuration and the setting (it used to be 'mean contains NaN or inf; rescale the metrics')."""
    spec = small_dbn("full")
    labels, x, lengths = _labelled(spec, 6, 10, 2, hide=0.0, missing=0.0)
    labels[..., 0] = np.where(labels[..., 0] == 2, 1, labels[..., 0])  # R = PP never occurs
    with pytest.raises(QSRKError, match=r"group 'a': configuration \(R=\w+, D=\w+\) has 0 complete labelled rows"
                                        r".*mean_strength 0"):
        fit(spec, (x, lengths, labels), supervised=SupervisedOptions(mean_strength=0.0))
    fitted = fit(spec, (x, lengths, labels))  # the default back-off gives it finite, documented moments
    assert np.all(np.isfinite(np.asarray(fitted.params.observations[0].mean)))
    # a label column that is empty throughout: the error names it, not the metrics
    none = labels.copy()
    none[..., 2] = -1
    with pytest.raises(QSRKError, match=r"needs labels of every variable; no row labels D \('qdc'\)"):
        fit(spec, (x, lengths, none))


@pytest.mark.parametrize("method", ["supervised", "em"])
def test_a_users_arrays_are_checked_before_any_fitting(method):
    """fit(spec, (metrics, lengths, labels)) from a user's arrays: lengths past T, inf metrics and labels out of
    range are refused by name, as the inference calls refuse them (the supervised counts used to raise an
    IndexError for a label out of range, call a column of inf 'all NaN' and accept lengths past T)."""
    spec = small_dbn("full")
    params = random_params(spec, 0)
    labels, x, _ = sample(spec, params, 3, 10, seed=1)
    lengths = np.full(3, 10)
    kw = {} if method == "supervised" else {"max_iters": 1, "progress": False}
    inf = x.copy()
    inf[..., 0] = np.inf
    too_high = labels.copy()
    too_high[0, 0, 0] = 7
    for data, message in (((x, np.array([10, 11, 5]), labels), r"lengths: expected \[3\] integers in 1..10"),
                          ((inf, lengths, labels), "metrics: contains inf"),
                          ((x, lengths, too_high), "labels: variable R takes indices -1..2, got 7")):
        with pytest.raises(QSRKError, match=message):
            fit(spec, data, method=method, **kw)
    assert fit(spec, (x, lengths, labels), method=method, **kw).spec == spec  # the same arrays, valid
