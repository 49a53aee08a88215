"""Any units: fitting standardises the metrics, so the same table in other units gives the same labels and the
same model rescaled; rank-deficient groups are refused at fit time; `qsrk fit` settings and `qsrk show`."""

import re

import numpy as np
import pytest
from specs import small_dbn

from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit
from qsr_kinematics.learning.standardise import (
    ColumnScaling,
    column_scaling,
    params_to_standard,
    params_to_user,
    robust_location_scale,
    transform_group,
)
from qsr_kinematics.model_io import Model, load_model, save_model
from qsr_kinematics.pipeline import predict, sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable
from qsr_kinematics.tracks import write_tracks

LABELS = ("rcc", "qtc", "qdc")


def _table(spec, sequences=12, steps=30, seed=3, pixels=250.0):
    """A labelled table drawn from a random model of `spec`, metrics multiplied by `pixels`."""
    df = sample_tracks(Model(spec, random_params(spec, seed), {}), sequences, steps, seed=seed + 1)
    df[list(spec.metric_columns)] = df[list(spec.metric_columns)] * pixels
    return df


def _rescaled(df, spec, factor):
    out = df.copy()
    out[list(spec.metric_columns)] = out[list(spec.metric_columns)] / factor
    return out


def _assert_scaled(big: Model, small: Model, factor: float):
    """big's means = factor x small's, covariances factor^2 x, to float32 precision; CPTs equal."""
    for gb, gs in zip(big.params.observations, small.params.observations, strict=True):
        mb, ms = np.asarray(gb.mean, np.float64), np.asarray(gs.mean, np.float64)
        np.testing.assert_allclose(mb, factor * ms, rtol=1e-4, atol=1e-5 * np.abs(mb).max())
        cb, cs = np.asarray(gb.cov, np.float64), np.asarray(gs.cov, np.float64)
        np.testing.assert_allclose(cb, factor**2 * cs, rtol=1e-3, atol=1e-5 * np.abs(cb).max())
    for tb, ts in zip(big.params.transitions, small.params.transitions, strict=True):
        np.testing.assert_allclose(tb, ts, atol=1e-4)  # EM: float32 E-step sums


@pytest.mark.parametrize("method", ["supervised", "em"])
def test_pixels_and_pixels_over_100_give_the_same_labels(method, tmp_path):
    spec = small_dbn("full")
    px = _table(spec)
    options = {}
    if method == "em":  # semi-supervised from 2 of 12 labelled sequences
        hidden = px["sequence"] >= "seq0002"
        for c in LABELS:
            px.loc[hidden, c] = ""
        options = {"init": "labels", "max_iters": 4, "progress": False}
    small = _rescaled(px, spec, 100.0)
    m_px, m_small = fit(spec, px, method, **options), fit(spec, small, method, **options)
    _assert_scaled(m_px, m_small, 100.0)
    pred_px, pred_small = predict(m_px, px, "filter"), predict(m_small, small, "filter")
    for c in LABELS:
        assert (pred_px[c].to_numpy() == pred_small[c].to_numpy()).all(), c
    # the scaling is kept in the model file, in the table's units
    save_model(m_px, tmp_path / "m.npz")
    stored = load_model(tmp_path / "m.npz").info["metric_scaling"]
    for col in spec.metric_columns:
        ratio = stored[col]["scale"] / m_small.info["metric_scaling"][col]["scale"]
        assert ratio == pytest.approx(100.0, rel=1e-6)


def test_unit_invariance_holds_where_a_fixed_floor_would_not():
    """A column in tiny units (values ~1e-3): a fixed 1e-4 variance floor would swamp its spread."""
    spec = small_dbn("diag")
    df = _table(spec, pixels=1.0)
    tiny = _rescaled(df, spec, 1000.0)
    _assert_scaled(fit(spec, df), fit(spec, tiny), 1000.0)


def test_params_round_trip_between_units_for_every_covariance_kind():
    for kind in ("full", "diag", "tied", "spherical"):
        spec = small_dbn(kind)
        params = random_params(spec, 1)
        cols = spec.metric_columns
        scale = np.array([2.0, 30.0, 0.5])
        if kind == "spherical":
            scale[:2] = np.sqrt((scale[0] ** 2 + scale[1] ** 2) / 2)
        scaling = ColumnScaling(cols, np.array([1.0, -3.0, 0.25]), scale)
        back = params_to_user(spec, params_to_standard(spec, params, scaling), scaling)
        for a, b in zip(params.observations, back.observations, strict=True):
            np.testing.assert_allclose(a.mean, b.mean, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(a.cov, b.cov, rtol=1e-5, atol=1e-7)
    with pytest.raises(QSRKError, match="no unit transform for observation params of type tuple"):
        transform_group((np.zeros(2), np.ones(2)), "full", np.ones(2), np.zeros(2))


def test_spherical_groups_share_one_scale_and_constant_columns_are_refused():
    spec = small_dbn("spherical")  # group a = (m1, m2) spherical, b = (m3,) diag
    df = _table(spec, pixels=1.0)
    df["m2"] = df["m2"] * 50.0
    from qsr_kinematics.learning.fit import as_source

    scaling = column_scaling(spec, as_source(spec, df)[0])
    assert scaling.scale[0] == scaling.scale[1] and scaling.scale[2] != scaling.scale[0]
    df["m3"] = 0.7
    with pytest.raises(QSRKError, match="column 'm3' has no spread"):
        fit(spec, df)
    assert robust_location_scale(np.array([0.0, 0.0, 0.0, 2.0, -2.0]))[1] > 0  # MAD 0: mean absolute deviation


def _rate_spec(covariance):
    return ModelSpec("rates", (Variable("Q", ("-", "0", "+"), ("Q",), "qtc"),),
                     (ObservationGroup("rates", ("m3", "m4", "m5"), ("Q",), covariance),), initial="joint")


def _dependent_rates(n=10, t=20, seed=0):
    rng = np.random.default_rng(seed)
    df = sample_tracks(Model(_rate_spec("diag"), random_params(_rate_spec("diag"), seed), {}), n, t, seed=seed)
    df["m4"] = rng.normal(0, 0.2, len(df))
    df["m5"] = rng.normal(0, 0.3, len(df))
    df["m3"] = df["m4"] + df["m5"]
    return df


@pytest.mark.parametrize("method", ["supervised", "em"])
def test_an_exact_linear_dependence_fails_at_fit_time_naming_the_metrics(method):
    df = _dependent_rates()
    options = {"progress": False} if method == "em" else {}
    with pytest.raises(QSRKError, match=r"'rates' \(full covariance\).*m3 - m4 - m5 ~ 0.*'diag'"):
        fit(_rate_spec("full"), df, method, **options)
    # the remedy works: a diagonal covariance fits no correlations
    model = fit(_rate_spec("diag"), df)
    assert model.info["metric_scaling"]["m3"]["scale"] > 0


def test_demo_like_metrics_pass_the_rank_check():
    """qsrnet's m1..m5 drawn from a random model (as in `make demo`'s part 1) are not rank deficient."""
    from qsr_kinematics.learning.fit import as_source
    from qsr_kinematics.learning.standardise import check_metric_rank
    from qsr_kinematics.spec import qsrnet

    spec = qsrnet()
    df = sample_tracks(Model(spec, random_params(spec, 0), {}), 20, 40, seed=1)
    source = as_source(spec, df)[0]
    check_metric_rank(spec, source, column_scaling(spec, source))


def _cli_data(tmp_path):
    spec = small_dbn("full")
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(spec.to_json())
    tracks = tmp_path / "t.csv"
    df = _table(spec)
    for unused in ("m4", "m5"):  # the track table demands m1..m5 even where the spec uses fewer (issue 13)
        df[unused] = 0.0
    write_tracks(df, tracks)
    return spec, str(spec_path), str(tracks)


def test_show_prints_the_params_means_and_sds(tmp_path, capsys):
    spec, spec_path, tracks = _cli_data(tmp_path)
    out = str(tmp_path / "m.npz")
    assert main(["fit", "--spec", spec_path, "--tracks", tracks, "--out", out]) == 0
    model = load_model(out)
    capsys.readouterr()
    assert main(["show", out, "--all"]) == 0
    text = capsys.readouterr().out
    assert "top transitions of R" in text
    checked = 0
    for g, group in enumerate(spec.observations):
        gp = model.params.observations[g]
        mean = np.asarray(gp.mean, np.float64)
        var = np.asarray(gp.cov, np.float64)
        var = np.diagonal(var, axis1=-2, axis2=-1) if group.covariance == "full" else var
        for idx in np.ndindex(*mean.shape[:-1]):
            cond = ", ".join(f'{x} = "{spec.variable(x).labels[i]}"' for x, i in zip(group.given, idx, strict=True))
            line = next(ln for ln in text.splitlines() if ln.startswith(f"  {cond} ("))
            for j, m in enumerate(group.metrics):
                mu, sd = re.search(rf"\b{m} = (\S+) \(sd (\S+)\)", line).groups()
                assert float(mu) == pytest.approx(mean[idx][j], rel=1e-5, abs=1e-9)
                assert float(sd) == pytest.approx(np.sqrt(var[idx][j]), rel=1e-5)
                checked += 1
    assert checked == 6 * 2 + 3
    capsys.readouterr()
    assert main(["show", out, "--top", "2"]) == 0
    text = capsys.readouterr().out
    assert "2 of 6; 4 left out (--all lists every one)" in text
    counts = model.info["group_config_counts"]["a"]
    best = int(np.argmax(counts))
    r, d = np.unravel_index(best, (3, 2))
    assert f'R = "{spec.variables[0].labels[r]}", D = "{spec.variables[2].labels[d]}" ({counts[best]:.1f} samples)' \
        in text


def test_fit_settings_reach_the_estimator(tmp_path, capsys):
    spec, spec_path, tracks = _cli_data(tmp_path)
    paths = {}
    for name, extra in (("default", []), ("flat", ["--pseudo-count", "1000"]), ("floor", ["--cov-floor", "1"])):
        paths[name] = str(tmp_path / f"{name}.npz")
        assert main(["fit", "--spec", spec_path, "--tracks", tracks, "--out", paths[name], *extra]) == 0
    models = {k: load_model(p) for k, p in paths.items()}
    q = spec.index("Q")

    def spread(model):  # how far Q's CPT rows are from uniform
        t = np.asarray(model.params.transitions[q], np.float64)
        return float(np.abs(t - 1.0 / t.shape[-1]).sum(-1).max())

    assert spread(models["default"]) > 0.5 and spread(models["flat"]) < 0.5 * spread(models["default"])
    # a floor of 1 adds at least one squared scale to every variance, in the table's units
    scale = models["default"].info["metric_scaling"]["m3"]["scale"]
    var = {k: np.asarray(m.params.observations[1].cov, np.float64) for k, m in models.items()}
    assert np.all(var["floor"] - var["default"] >= 0.99 * scale**2)
    np.testing.assert_allclose(models["flat"].params.observations[0].mean, models["default"].params.observations[0].mean)


def test_fit_settings_refused_where_they_do_not_apply(tmp_path, capsys):
    _, spec_path, tracks = _cli_data(tmp_path)
    out = tmp_path / "m.npz"
    assert main(["fit", "--spec", spec_path, "--tracks", tracks, "--out", str(out), "--method", "em",
                 "--cov-floor", "1e-3", "--no-progress"]) == 2
    assert "--cov-floor applies to --method supervised, got --method em" in capsys.readouterr().err
    assert main(["fit", "--spec", spec_path, "--tracks", tracks, "--out", str(out), "--pseudo-count", "-1"]) == 2
    assert "--pseudo-count: expected a finite number > 0, got -1.0" in capsys.readouterr().err
    assert not out.exists()
