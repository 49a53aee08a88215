"""Observation-group kinds (Student-t, mixture, noisy threshold): the engine against the dense float64
reference (scipy densities, numerical integration for thresholds), with missing metrics and clamped labels."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from specs import KIND_SPECS

from qsr_kinematics.inference import engine_for
from qsr_kinematics.inference.kinds import threshold_loglik
from qsr_kinematics.learning.priors import PriorOptions, group_log_prior
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec


def _data(spec, seed, b=3, t=8):
    params = random_params(spec, seed)
    _, x, _ = sample(spec, params, b, t, seed=seed + 100)
    rng = np.random.default_rng(seed + 7)
    x[rng.random(x.shape) < 0.25] = np.nan
    x[0, 3, :] = np.nan  # a fully missing step
    return params, x, np.array([t, t - 3, 1][:b])


@pytest.mark.parametrize("index", range(len(KIND_SPECS)))
def test_every_inference_call_matches_the_dense_reference(index):
    spec = KIND_SPECS[index]
    params, x, lengths = _data(spec, 30 + index)
    rng = np.random.default_rng(index)
    labels = np.where(rng.random(x.shape[:2] + (3,)) < 0.3, rng.integers(0, 2, size=x.shape[:2] + (3,)),
                      -1).astype(np.int32)
    labels[1] = -1  # one sequence unlabelled within the clamped program
    engine = engine_for(spec)
    states, init, trans = ref.dense_model(spec, params)
    # labels=None compiles every call a second time (no clamping potentials, the same emissions for every
    # kind, 20 s a spec on a slow host): run on the first spec only; tests/test_inference_reference.py runs it
    # on the Gaussian specs
    for lab in (None, labels) if index == 0 else (labels,):
        loglik = np.asarray(engine.log_likelihood(params, x, lengths, labels=lab))
        filt = np.asarray(engine.filter_joint(params, x, lengths, labels=lab).marginals)
        smooth = np.asarray(engine.smooth_joint(params, x, lengths, labels=lab).marginals)
        vit = engine.viterbi(params, x, lengths, labels=lab)
        for b in range(x.shape[0]):
            n = lengths[b]
            ll = ref.emission_loglik(spec, params, states, x[b, :n].astype(np.float64))
            if lab is not None:
                ll = ll + ref.clamp_log_evidence(states, lab[b, :n])
            lik, alpha, gamma = ref.forward_backward(init, trans, ll)
            np.testing.assert_allclose(loglik[b], lik, rtol=1e-5, atol=2e-3)
            np.testing.assert_allclose(filt[b, :n], alpha, atol=2e-4)
            np.testing.assert_allclose(smooth[b, :n], gamma, atol=2e-4)
            _, best = ref.viterbi(init, trans, ll)
            path = np.asarray(vit.states)[b, :n]
            np.testing.assert_allclose(ref.path_log_prob(init, trans, ll, path), best, rtol=1e-5, atol=2e-3)


def test_emission_log_likelihoods_match_reference_per_state():
    spec = KIND_SPECS[0]
    params, x, lengths = _data(spec, 3, b=2, t=6)
    le = np.asarray(engine_for(spec).emission_log_likelihoods(params, x, lengths))
    states = list(itertools.product(*[range(n) for n in spec.sizes]))
    for b in range(2):
        n = lengths[b]
        np.testing.assert_allclose(le[b, :n], ref.emission_loglik(spec, params, states, x[b, :n].astype(float)),
                                   rtol=1e-4, atol=2e-3)


BOUNDARIES = np.array([-0.05, 0.05, 0.4])
TAILS = np.array([0.2, 0.3])


@pytest.mark.parametrize("sigma", [1e-3, 0.02, 0.3])
def test_threshold_density_matches_quadrature(sigma):
    """Every interval kind (lower tail, bounded, upper tail) at points up to 8 sigma past the boundaries."""
    m = np.concatenate([BOUNDARIES[:, None] + sigma * np.array([-8, -3, -1, -0.2, 0, 0.2, 1, 3, 8])[None, :]]
                       ).reshape(-1)
    got = np.asarray(threshold_loglik(jnp.asarray(m, jnp.float32), jnp.asarray(BOUNDARIES, jnp.float32),
                                      jnp.float32(sigma), jnp.asarray(TAILS, jnp.float32)))
    for i, mi in enumerate(m):
        for k in range(len(BOUNDARIES) + 1):
            expect = ref.threshold_logpdf(float(mi), BOUNDARIES, sigma, TAILS, k)
            np.testing.assert_allclose(got[i, k], expect, atol=2e-3 + 1e-4 * abs(expect))


def test_threshold_density_is_normalised_and_finite_far_out():
    sigma = 0.02
    grid = np.linspace(-10, 10, 400_001)
    ll = np.asarray(threshold_loglik(jnp.asarray(grid, jnp.float32), jnp.asarray(BOUNDARIES, jnp.float32),
                                     jnp.float32(sigma), jnp.asarray(TAILS, jnp.float32)), dtype=np.float64)
    mass = np.trapezoid(np.exp(ll), grid, axis=0)
    np.testing.assert_allclose(mass, 1.0, atol=2e-4)
    far = np.asarray(threshold_loglik(jnp.asarray([-1e4, 1e4, 1e-30], jnp.float32), jnp.asarray(BOUNDARIES,
                     jnp.float32), jnp.float32(1e-6), jnp.asarray(TAILS, jnp.float32)))
    assert not np.isnan(far).any()
    assert np.isfinite(far[2, 1]) and np.isclose(far[2, 1], -np.log(0.1), atol=1e-4)


def test_vanishing_noise_is_the_rule_and_missing_scores_zero():
    rng = np.random.default_rng(0)
    m = rng.uniform(-1, 1.5, size=2000)
    ll = np.asarray(threshold_loglik(jnp.asarray(m, jnp.float32), jnp.asarray(BOUNDARIES, jnp.float32),
                                     jnp.float32(1e-5), jnp.asarray(TAILS, jnp.float32)))
    np.testing.assert_array_equal(ll.argmax(-1), np.searchsorted(BOUNDARIES, m, side="right"))
    nan = np.asarray(threshold_loglik(jnp.asarray([np.nan], jnp.float32), jnp.asarray(BOUNDARIES, jnp.float32),
                                      jnp.float32(0.1), jnp.asarray(TAILS, jnp.float32)))
    np.testing.assert_array_equal(nan, 0.0)


def test_gradients_of_every_kind_are_finite_under_jit_and_vmap():
    spec = KIND_SPECS[0]
    params, x, lengths = _data(spec, 5)
    engine = engine_for(spec)

    def total(p):
        return jnp.sum(engine.log_likelihood(p, x, lengths))

    grads = jax.jit(jax.grad(total))(params)
    for leaf in jax.tree.leaves(grads.observations):
        assert np.isfinite(np.asarray(leaf)).all()
    per_seq = jax.vmap(lambda xi, n: engine.log_likelihood(params, xi[None], n[None])[0])(x, jnp.asarray(lengths))
    np.testing.assert_allclose(np.asarray(per_seq), np.asarray(engine.log_likelihood(params, x, lengths)),
                               rtol=1e-5)


def test_em_from_ten_percent_labels_recovers_threshold_noise_and_accuracy():
    """Data sampled from a model with threshold emissions: EM from 10 % labelled steps recovers sigma within
    10 % (and within 2 % of the fit to every label) and the Viterbi accuracy within 1 point of the true model
    (the issue's learning target), from the default starts: on semi-supervised data the two informed ones,
    ("thresholds", "labels"); 10 iterations (the measurement below ran 15). Measured over
    random_params seeds 3-8 (2026-12-25, docs/learning.md "Starts"): from "thresholds" alone EM ends in a local
    optimum on 7 and 8 (Viterbi 91 % and 82 % against 99.98 %), from "labels" alone on 4 (97.4 %); the better
    log-posterior of the two is within 1 point on all six. Seed 8 is one where "thresholds" alone fails. On 4
    and 6 sigma is data-limited at this size (the fit to every label is 8-12 % off the truth)."""
    from qsr_kinematics.learning import fit

    spec = KIND_SPECS[0]
    truth = random_params(spec, 8)
    labels, x, _ = sample(spec, truth, 40, 100, seed=1)
    partial = np.where(np.random.default_rng(0).random(labels.shape) < 0.1, labels, -1)
    model, hist = fit(spec, (x, np.full(40, 100), partial), method="em", max_iters=10, progress=False,
                      history=True)
    assert len(hist["restarts"]) == 2  # the default's two informed starts on semi-supervised data
    every_label = fit(spec, (x, np.full(40, 100), labels))
    for g in (2, 3):  # the two threshold groups
        sigma = float(model.params.observations[g].sigma)
        np.testing.assert_allclose(sigma, float(truth.observations[g].sigma), rtol=0.10)
        np.testing.assert_allclose(sigma, float(every_label.params.observations[g].sigma), rtol=0.02)
    test_labels, test_x, _ = sample(spec, truth, 40, 100, seed=7)
    engine = engine_for(spec)

    def accuracy(params):
        path = np.asarray(engine.unravel(engine.viterbi(params, test_x).states))
        return (path == test_labels).mean()

    assert accuracy(model.params) >= accuracy(truth) - 0.01


def test_supervised_fit_recovers_each_kind_and_survives_a_model_file(tmp_path):
    from qsr_kinematics.learning import fit
    from qsr_kinematics.model_io import load_model, save_model

    spec = KIND_SPECS[1]  # Student-t with dof fixed at 4, diag mixture, thresholds
    truth = random_params(spec, 4)
    labels, x, _ = sample(spec, truth, 60, 100, seed=2)
    model = fit(spec, (x, np.full(60, 100), labels))
    t_fit, t_true = model.params.observations[0], truth.observations[0]
    np.testing.assert_array_equal(np.asarray(t_fit.dof), 4.0)  # the spec fixes it
    counts = np.zeros(t_true.dof.shape)  # the group is given (R, D): compare the well-sampled configurations
    np.add.at(counts, (labels[..., 0].ravel(), labels[..., 2].ravel()), 1)
    well = counts >= 100
    assert well.sum() >= 3
    np.testing.assert_allclose(np.asarray(t_fit.mean)[well], np.asarray(t_true.mean)[well], atol=0.02)
    for g in (2, 3):
        fitted, true = model.params.observations[g], truth.observations[g]
        np.testing.assert_allclose(float(fitted.sigma), float(true.sigma), rtol=0.1)
        np.testing.assert_allclose(np.asarray(fitted.tails), np.asarray(true.tails), rtol=0.15)
        np.testing.assert_array_equal(np.asarray(fitted.boundaries), np.asarray(true.boundaries))
    save_model(model, tmp_path / "kinds.npz")
    back = load_model(tmp_path / "kinds.npz")
    for a, b in zip(jax.tree.leaves(model.params), jax.tree.leaves(back.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_threshold_fit_is_unit_free():
    """The same table in two units: the fitted thresholds (boundaries fitted too) scale exactly, the labels
    are the same."""
    from qsr_kinematics.learning import fit

    spec = KIND_SPECS[2]  # fit_boundaries on the m3 group; its rule is in the data's units
    truth = random_params(spec, 5)
    labels, x, _ = sample(spec, truth, 20, 80, seed=3)
    a = fit(spec, (x, np.full(20, 80), labels)).params.observations[2]
    scaled_spec = ModelSpec.from_dict({**spec.to_dict(), "observations": [
        {**g.to_dict(), "boundaries": [100 * b for b in g.rule.boundaries]} if g.name == "Q_m3" else g.to_dict()
        for g in spec.observations]})
    x100 = x.copy()
    x100[..., spec.metric_columns.index("m3")] *= 100
    b = fit(scaled_spec, (x100, np.full(20, 80), labels)).params.observations[2]
    for field in ("boundaries", "sigma", "tails"):
        np.testing.assert_allclose(100 * np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), rtol=1e-3)
    # fixed (not fitted) boundaries come back exactly as the spec gives them, in either unit (they went
    # through float32 standardisation and back: 0.5 as 0.499986)
    x_far = x.copy()
    x_far[..., spec.metric_columns.index("m5")] += 1000.0  # the boundary 1.0 far below the data: standardised
    for model_spec, x_table in ((spec, x), (scaled_spec, x100), (spec, x_far)):  # and back, it lost 1e-4
        model = fit(model_spec, (x_table, np.full(20, 80), labels))
        for group, gp in zip(model_spec.observations, model.params.observations, strict=True):
            if group.kind == "threshold" and not group.fit_boundaries:
                np.testing.assert_array_equal(np.asarray(gp.boundaries), np.float32(group.rule.boundaries))


@pytest.mark.parametrize("sigma", [1e-3, 0.02])
def test_outlier_threshold_density_matches_quadrature_and_is_normalised(sigma):
    """The two-scale noise: (1 - w) p_sigma + w p_(r sigma) per interval, against quadrature of each term."""
    from qsr_kinematics.inference.kinds import interval_loglik

    w, r = 0.15, 12.0
    args = (jnp.asarray(BOUNDARIES, jnp.float32), jnp.float32(sigma), jnp.asarray(TAILS, jnp.float32),
            jnp.float32(w), jnp.float32(r))
    m = (BOUNDARIES[:, None] + sigma * np.array([-30, -8, -1, 0, 1, 8, 30])[None, :]).reshape(-1)
    got = np.asarray(interval_loglik(jnp.asarray(m, jnp.float32), *args, outliers=True))
    for i, mi in enumerate(m):
        for k in range(len(BOUNDARIES) + 1):
            expect = ref.threshold_logpdf(float(mi), BOUNDARIES, sigma, TAILS, k, w, r)
            np.testing.assert_allclose(got[i, k], expect, atol=2e-3 + 1e-4 * abs(expect))
    grid = np.linspace(-10, 10, 400_001)
    ll = np.asarray(interval_loglik(jnp.asarray(grid, jnp.float32), *args, outliers=True), np.float64)
    np.testing.assert_allclose(np.trapezoid(np.exp(ll), grid, axis=0), 1.0, atol=2e-4)
    # off, the same fields give the one-scale density exactly
    np.testing.assert_array_equal(np.asarray(interval_loglik(jnp.asarray(m, jnp.float32), *args, outliers=False)),
                                  np.maximum(np.asarray(threshold_loglik(jnp.asarray(m, jnp.float32), *args[:3])),
                                             np.finfo(np.float32).min))


def test_supervised_fit_recovers_the_outlier_share_and_scale():
    """Data sampled with a two-scale noise on m5 | D (KIND_SPECS[2]): supervised fitting recovers the core
    sigma, the outlier share and their scale."""
    from qsr_kinematics.learning import fit

    spec = KIND_SPECS[2]
    truth = random_params(spec, 6)
    labels, x, _ = sample(spec, truth, 60, 100, seed=4)
    fitted, true = fit(spec, (x, np.full(60, 100), labels)).params.observations[3], truth.observations[3]
    assert spec.observations[3].outliers and float(true.outlier_weight) > 0.04
    np.testing.assert_allclose(float(fitted.sigma), float(true.sigma), rtol=0.1)
    np.testing.assert_allclose(float(fitted.outlier_weight), float(true.outlier_weight), atol=0.03)
    np.testing.assert_allclose(float(fitted.outlier_scale), float(true.outlier_scale), rtol=0.25)


def test_outlier_option_round_trips_and_older_model_files_load(tmp_path):
    """`outliers` in spec JSON (written only when on; not a bool: a named error), and a model file saved before
    Threshold had its outlier fields loads with their defaults (no outliers)."""
    from qsr_kinematics.errors import QSRKError
    from qsr_kinematics.model_io import Model, load_model, save_model

    spec = KIND_SPECS[2]
    back = ModelSpec.from_json(spec.to_json())
    assert back.observations[3].outliers and not back.observations[2].outliers
    assert "outliers" not in spec.observations[2].to_dict()
    bad = spec.to_dict()
    bad["observations"][3]["outliers"] = "yes"
    with pytest.raises(QSRKError, match=r"outliers: expected true or false, got 'yes'"):
        ModelSpec.from_dict(bad)
    plain = KIND_SPECS[0]
    save_model(Model(plain, random_params(plain, 1)), tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz", allow_pickle=False) as data:
        old = {k: data[k] for k in data.files if "outlier" not in k}
    assert len(old) < len(np.load(tmp_path / "new.npz").files)
    np.savez(tmp_path / "old.npz", **old)
    loaded = load_model(tmp_path / "old.npz")
    for g in (2, 3):
        assert float(loaded.params.observations[g].outlier_weight) == 0.0
        assert float(loaded.params.observations[g].outlier_scale) == 1.0


def test_m_step_rows_are_padded_to_buckets_without_changing_the_fit(monkeypatch):
    """fit_group pads rows with weight-0 rows to a bucket of N (densities._pad_rows), so that fits on many
    row counts compile a few solvers, not one per N; the objective, hence the fit, is the same as unpadded.
    The cap on compiled shapes is checked at 2 instead of SOLVER_SHAPES (4): each shape is a compilation of
    the L-BFGS run, about 15 s on a slow CI host."""
    from qsr_kinematics.learning import densities
    from qsr_kinematics.spec import qsrnet

    rng = np.random.default_rng(3)
    for n in (1, 9, 17, 100, 1000, 4097):
        x, w = rng.normal(size=(n, 2)).astype(np.float32), rng.random((n, 3)).astype(np.float32)
        px, pw = densities._pad_rows(x, w)
        assert n <= len(px) <= 1.125 * n and len(px) == len(pw)
        np.testing.assert_array_equal(px[:n], x)
        np.testing.assert_array_equal(pw[:n], w)
        assert not pw[n:].any()
    spec = qsrnet(observations="calculi")
    g = next(i for i, grp in enumerate(spec.observations) if grp.name == "D_m2")
    truth = rng.uniform(0, 3, size=1001)
    rows = (truth + rng.normal(0, 0.05, size=1001))[:, None].astype(np.float32)
    weights = np.eye(5, dtype=np.float32)[np.searchsorted([0.5, 1.0, 1.5, 2.0], truth)]
    floors = densities.floors_for(rows)
    start = densities.initial_group(spec, g, None, rows, weights, floors)
    _, gained = densities.fit_group(spec, g, start, rows, weights, floors)
    assert gained
    run, shapes = densities._SOLVERS[("threshold", 4, False, False), 100, PriorOptions()]
    fl = densities.Floors(*(jnp.asarray(a, jnp.float32) for a in floors))
    cur = type(start)(*(jnp.asarray(a, jnp.float32) for a in start))
    u0 = densities.to_unconstrained(spec.observations[g], cur, fl)
    hyper = densities.rows_hyper(rows)
    objective = [float(run(u0, cur, fl, jnp.asarray(a), jnp.asarray(b), hyper)[1])
                 for a, b in ((rows, weights), densities._pad_rows(rows, weights))]
    np.testing.assert_allclose(objective[1], objective[0], rtol=1e-6)  # weight-0 rows add nothing
    run.clear_cache()  # the two direct calls above are not fit_group's: start its bookkeeping afresh
    shapes.clear()
    monkeypatch.setattr(densities, "SOLVER_SHAPES", 2)
    for n in (200, 300, 400):  # three buckets (208, 320, 416 rows), one more than it keeps: at most 2 compiled
        densities.fit_group(spec, g, start, rows[:n], weights[:n], densities.floors_for(rows[:n]))
        assert 1 <= run._cache_size() <= 2 and len(shapes) == run._cache_size()
    before = run._cache_size()
    densities.fit_group(spec, g, start, rows[:400], weights[:400], densities.floors_for(rows[:400]))
    assert run._cache_size() == before  # a shape compiled already is reused, not dropped


def test_separable_rows_keep_one_shape_while_em_weights_shift():
    """A separable solve reads each configuration's rows with weight > 0 (densities._rows_per_config). Under
    EM's soft weights responsibilities underflow to 0 at different rows from one iteration to the next; the
    padded row count must not follow them from bucket to bucket (each new shape compiled the solver again:
    9 compilations in a 10-iteration EM fit of KIND_SPECS[0], 5 with this, 89 -> 64 s), while one-hot
    weights keep the short per-configuration rows of the largest configuration."""
    from qsr_kinematics.learning import densities

    rng = np.random.default_rng(0)
    n, s = 4000, 3
    x = rng.normal(size=(n, 2)).astype(np.float32)
    shapes = set()
    for alive in (0.55, 0.7, 0.9, 1.0):  # the share of rows whose weight has not underflowed to 0
        w = rng.random((n, s)).astype(np.float32) * (rng.random((n, s)) < alive)
        xs, ws = densities._rows_per_config(x, w)
        shapes.add(xs.shape)
        for c in range(s):  # each configuration's rows, in order, then weight-0 padding
            sel = np.flatnonzero(w[:, c] > 0)
            np.testing.assert_array_equal(ws[c, : len(sel)], w[sel, c])
            np.testing.assert_array_equal(xs[c, : len(sel)], x[sel])
            assert not ws[c, len(sel):].any()
    assert shapes == {(s, densities._row_bucket(n), 2)}
    one_hot = np.eye(s, dtype=np.float32)[rng.choice(s, size=n, p=[0.3, 0.3, 0.4])]
    xs, _ = densities._rows_per_config(x, one_hot)
    largest = int(one_hot.sum(0).max())
    assert xs.shape == (s, densities._row_bucket(largest), 2) and largest < n / 2
    # an EM start fitted to the labelled subset pads as the M-steps pad all rows (fit_supervised as_start)
    xs, ws = densities._rows_per_config(x[:300], one_hot[:300], min_rows=n)
    assert xs.shape == (s, densities._row_bucket(n), 2) and not ws[:, 300:].any()
    px, pw = densities._pad_rows(x[:300], one_hot[:300], min_rows=n)
    assert px.shape == (densities._row_bucket(n), 2) and not pw[300:].any()


def _student_t_rows(scale=1.0):
    """KIND_SPECS[0]'s Student-t group (full 2-D, given (R, D): 6 configurations, one of them with a single
    row and one empty) on 20 x 60 sampled steps with 10 % of the metrics missing, standardised, times `scale`;
    the true configurations [N, 2] and their one-hot weights [N, 6]."""
    from qsr_kinematics.params import group_config_shape

    spec = KIND_SPECS[0]
    labels, x, _ = sample(spec, random_params(spec, 5), 20, 60, seed=3)
    x[np.random.default_rng(0).random(x.shape) < 0.1] = np.nan
    group = spec.observations[0]
    rows = x[..., [spec.metric_columns.index(m) for m in group.metrics]].reshape(-1, 2)
    given = labels[..., [[v.name for v in spec.variables].index(v) for v in group.given]].reshape(-1, 2)
    rows = (rows - np.nanmedian(rows, 0)) / np.nanstd(rows, 0) * scale
    keep = ~np.isnan(rows).all(-1)
    cfg = group_config_shape(spec, 0)
    weights = np.eye(int(np.prod(cfg)), dtype=np.float32)[np.ravel_multi_index(tuple(given[keep].T), cfg)]
    return spec, rows[keep].astype(np.float32), given[keep], weights


def test_student_t_fit_reaches_a_stationary_point_in_any_units():
    """The supervised Student-t fit (dof fitted, with its Gamma prior) ends where the gradient of its objective
    is at float32's noise level, and the same rows in other units give the same dof and scaled means. The one
    L-BFGS run over all configurations that it replaces stopped with a gradient norm of 2e-3 to 1e-2, at dof
    5.1-7.1 against optima of 8.4-12.2, wherever rounding had it stall."""
    from qsr_kinematics.learning import densities
    from qsr_kinematics.learning.supervised import SupervisedOptions, _gaussian_moments

    fits = {}
    for scale in (1.0, 1.0001, 100.0):
        spec, rows, labels, weights = _student_t_rows(scale)
        complete = ~np.isnan(rows).any(-1)
        gaussian, _ = _gaussian_moments(spec, 0, rows[complete], labels[complete], SupervisedOptions())
        floors = densities.floors_for(rows)
        start = densities.initial_group(spec, 0, gaussian, rows, weights, floors)
        fitted, gained = densities.fit_group(spec, 0, start, rows, weights, floors)
        assert gained
        fits[scale] = fitted
        group = spec.observations[0]
        fl = densities.Floors(*(jnp.asarray(a, jnp.float32) for a in floors))
        current = type(fitted)(*(jnp.asarray(a) for a in fitted))

        def objective(u, rows=rows, weights=weights, group=group, fl=fl, current=current):
            gp = densities.to_group(group, u, fl, current)
            ll = densities.group_log_density(KIND_SPECS[0], 0, gp, jnp.asarray(rows))
            data = jnp.sum(weights * jnp.where(weights > 0, ll, 0.0))
            prior = group_log_prior(group, gp, densities.rows_hyper(rows), PriorOptions())
            return -(data + prior) / weights.sum()

        u = densities.to_unconstrained(group, current, fl)
        # the one-row configuration sits at the covariance floor, where float32 leaves the excess over the floor
        # slightly indefinite: its unconstrained form stays finite, so a fit from this one can move on
        assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree.leaves(u))
        grad = jax.grad(objective)(u)
        # the configurations with rows to fit (the one-row one's gradient points further into the floor, the
        # empty one's is the prior's)
        fitted_rows = weights.sum(0).reshape(3, 2) >= 10
        assert fitted_rows.sum() == 4
        norm = float(np.sqrt(sum(np.sum(np.asarray(a)[fitted_rows] ** 2) for a in jax.tree.leaves(grad))))
        assert norm < 1e-3, (scale, norm)
        again, gained = densities.fit_group(spec, 0, fitted, rows, weights, floors)  # EM's next M-step, in effect
        assert gained and all(np.isfinite(np.asarray(a)).all() for a in again)
    for scale in (1.0001, 100.0):
        np.testing.assert_allclose(fits[scale].dof, fits[1.0].dof, rtol=1e-3)
        np.testing.assert_allclose(fits[scale].mean / scale, fits[1.0].mean, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("covariance", ["full", "diag", "spherical", "tied"])
def test_log_prior_of_every_kind_matches_scipy(covariance):
    """priors.log_prior, group by group, against scipy's densities written out per configuration and component:
    Dirichlet(1 + a) rows (an initial table is one distribution over its joint entries), the Gaussian's (inverse-Wishart or inverse-gamma) x normal prior for a Gaussian
    group and for each mixture component (with Dirichlet(1 + a) weights), Gamma on fitted Student-t dof."""
    import dataclasses

    from scipy import stats

    from qsr_kinematics.learning.priors import GroupHyper, log_prior
    from qsr_kinematics.params import full_covariance
    from qsr_kinematics.spec import ObservationGroup

    base = KIND_SPECS[0]
    groups = (ObservationGroup("gauss", ("m1", "m2"), ("R", "D"), covariance),
              ObservationGroup("mix", ("m4", "m3"), ("Q",), covariance, "mixture", components=3),
              base.observations[0])  # Student-t, dof fitted
    spec = dataclasses.replace(base, observations=groups)
    params = random_params(spec, 3)
    prior = PriorOptions(pseudo_count=0.7, mean_strength=0.3, cov_strength=2.0, cov_scale=0.05, dof_shape=2.5,
                         dof_rate=0.2)
    rng = np.random.default_rng(0)
    hyper = tuple(GroupHyper(rng.normal(size=2), rng.uniform(0.5, 2.0, size=2)) for _ in groups)
    d = 2
    nu, alpha = d + 1 + prior.cov_strength, 1 + prior.cov_strength / 2

    def gaussian_part(mean, cov, shape, h):
        mean = np.asarray(mean, np.float64).reshape(-1, d)
        covs = np.asarray(full_covariance(covariance, jnp.asarray(cov), shape, d), np.float64).reshape(-1, d, d)
        total = sum(stats.multivariate_normal(h.mu0, c / prior.mean_strength).logpdf(m)
                    for m, c in zip(mean, covs, strict=True))
        if covariance in ("full", "tied"):
            psi = (nu + d + 1) * prior.cov_scale * np.diag(h.var0)
            return total + sum(stats.invwishart(df=nu, scale=psi).logpdf(c)
                               for c in (covs if covariance == "full" else covs[:1]))
        beta = (alpha + 1) * prior.cov_scale * h.var0
        var = np.asarray(cov, np.float64).reshape(-1, d if covariance == "diag" else 1)
        b = beta if covariance == "diag" else np.full(1, beta.mean())
        return total + stats.invgamma(alpha, scale=b).logpdf(var).sum()

    def dirichlet_rows(table):
        rows = np.asarray(table, np.float64).reshape(-1, np.shape(table)[-1])
        return sum(stats.dirichlet(np.full(rows.shape[1], 1 + prior.pseudo_count)).logpdf(r / r.sum()) for r in rows)

    gauss, mix, t = params.observations
    expect = (sum(dirichlet_rows(np.reshape(p, (1, -1))) for p in params.initial) + sum(dirichlet_rows(p) for p in params.transitions)
              + gaussian_part(gauss.mean, gauss.cov, np.shape(gauss.mean)[:-1], hyper[0])
              + dirichlet_rows(mix.weights) + gaussian_part(mix.mean, mix.cov, np.shape(mix.weights), hyper[1])
              + stats.gamma(prior.dof_shape, scale=1 / prior.dof_rate).logpdf(np.asarray(t.dof, np.float64)).sum())
    got = float(jax.jit(lambda p: log_prior(spec, p, hyper, prior))(params))
    np.testing.assert_allclose(got, expect, rtol=2e-5)


def test_supervised_mixture_keeps_an_empty_component_near_the_data():
    """Data sampled from random_params seed 8 of KIND_SPECS[0]: one mixture configuration has 85 unimodal rows,
    and without a prior its second component lost its weight (1e-6) and drifted, flat in its mean, to 3.7e6
    standard deviations out, where float32 densities are noise; that component then won every row (Viterbi
    QTC 13 % against the truth's 99.98 %). With the Dirichlet weights and Gaussian components' prior every
    mean stays among the data and the fit to every label decodes as well as the truth."""
    from qsr_kinematics.learning import fit

    spec = KIND_SPECS[0]
    truth = random_params(spec, 8)
    labels, x, _ = sample(spec, truth, 40, 100, seed=1)
    model = fit(spec, (x, np.full(40, 100), labels))
    mix = model.params.observations[1]
    m4 = x[..., spec.metric_columns.index("m4")]
    assert np.all(np.abs(np.asarray(mix.mean)) <= np.nanmax(np.abs(m4)))
    assert np.all(np.asarray(mix.weights) > 0.01)
    test_labels, test_x, _ = sample(spec, truth, 40, 100, seed=7)
    engine = engine_for(spec)

    def accuracy(params):
        return (np.asarray(engine.unravel(engine.viterbi(params, test_x).states)) == test_labels).mean()

    assert accuracy(model.params) >= accuracy(truth) - 0.01


def test_dof_prior_flags_reach_the_supervised_fit(tmp_path, capsys):
    """qsrk fit --dof-shape / --dof-rate: a tight Gamma prior (mean 100, sd 2.2) holds every fitted Student-t
    dof near 100, where the default prior leaves the data's (far from 100); a bad value is refused by name."""
    from qsr_kinematics.cli import main
    from qsr_kinematics.model_io import Model, load_model
    from qsr_kinematics.pipeline import sample_tracks
    from qsr_kinematics.tracks import write_tracks

    spec = KIND_SPECS[0]  # the contact group is a Student-t with dof fitted
    tracks, spec_path = tmp_path / "t.csv", tmp_path / "spec.json"
    write_tracks(sample_tracks(Model(spec, random_params(spec, 5)), 10, 40, seed=2), tracks)
    spec_path.write_text(spec.to_json())
    out = tmp_path / "tight.npz"
    assert main(["fit", "--spec", str(spec_path), "--tracks", str(tracks), "--out", str(out), "--dof-shape", "2000",
                 "--dof-rate", "20"]) == 0
    dof = np.asarray(load_model(out).params.observations[0].dof, np.float64)
    # with the default prior the same data give dof 3.7-14.2 (10, its mode, where a configuration has no rows)
    assert np.all(np.abs(dof - 100) < 5), dof
    assert main(["fit", "--spec", str(spec_path), "--tracks", str(tracks), "--out", str(tmp_path / "x.npz"),
                 "--dof-rate", "0"]) == 2
    assert "--dof-rate: expected a finite number > 0, got 0.0" in capsys.readouterr().err
