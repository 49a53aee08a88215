"""Sampled models are identifiable from the metrics; the EM initialisation finds what the metrics can tell."""

import numpy as np
import pytest

from qsr_kinematics.calculi import RCC5, dead_zone_from_rates, rcc_from_centre_distance
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import engine_for
from qsr_kinematics.learning.fit import threshold_pseudo_labels
from qsr_kinematics.learning.supervised import _additive_backoff
from qsr_kinematics.sampling import CONTACT_SIZE, random_params, sample
from qsr_kinematics.spec import qsrnet


def test_rcc_from_centre_distance_known_values():
    m1 = [0.2, 0.0, 0.0, 0.0, 0.0, 0.005, np.nan, 0.0]
    m2 = [0.5, 0.3, 0.02, 0.1, 0.1, 0.1, 0.1, np.nan]
    m4 = [0.0, 0.0, 0.3, 0.05, 0.3, np.nan, 0.0, 0.0]
    m5 = [0.0, 0.0, 0.0, -0.3, -0.05, np.nan, 0.0, 0.0]
    assert list(rcc_from_centre_distance(m1, m2, m4, m5)) == ["DC", "PO", "EQ", "PP", "PPi", "PP", "", ""]
    assert list(rcc_from_centre_distance([0.0], [0.1], [0.0], [0.0], inside_distance=0.05)) == ["PO"]
    with pytest.raises(QSRKError, match="equal_distance <= inside_distance"):
        rcc_from_centre_distance(m1, m2, m4, m5, equal_distance=0.2, inside_distance=0.1)


def test_dead_zone_is_the_midpoint_of_still_and_moving_speeds():
    rng = np.random.default_rng(0)
    still = rng.normal(0.0, 0.05, 4000)
    moving = rng.choice([-1.0, 1.0], 4000) * 0.4 + rng.normal(0.0, 0.05, 4000)
    zone = dead_zone_from_rates(np.concatenate([still, moving, [np.nan]]))
    # 2-means on |rate|: (E|still| + E|moving|) / 2 = (0.05 sqrt(2 / pi) + 0.4) / 2 = 0.22
    assert zone == pytest.approx(0.22, abs=0.01)
    assert np.mean(np.abs(still) > zone) < 0.001 and np.mean(np.abs(moving) <= zone) < 0.001
    assert dead_zone_from_rates(rng.normal(0.0, 0.001, 100)) == 0.05  # no motion: the calculus' dead zone
    assert dead_zone_from_rates([np.nan]) == 0.05


def test_sampled_relations_have_their_physical_signatures():
    spec = qsrnet()
    r = {name: i for i, name in enumerate(spec.variables[0].labels)}
    qtc = spec.variables[1].labels
    for seed in (0, 1):
        p = random_params(spec, seed)
        mean = np.asarray(p.observations[0].mean)  # [R, Q, D, (m1..m5)]
        sd = np.sqrt(np.diagonal(np.asarray(p.observations[0].cov), axis1=-2, axis2=-1))
        m1, m2 = mean[..., 0, 0], mean[..., 0, 1]  # D = very_close
        contact = [r[x] for x in ("PO", "EQ", "PP", "PPi")]
        assert np.abs(mean[contact, ..., 0]).max() < 0.02 and (m1[r["DC"]] > 0.05).all()
        assert (sd[contact, ..., 0] < 0.02).all() and (sd[r["DC"], ..., 0] > 0.03).all()
        # centre distance at contact: EQ ~ 0 < PP = PPi ~ 0.3 s < PO ~ 0.8 s < DC (> s)
        assert (np.abs(m2[r["EQ"]]) < 0.03).all()
        for rel in ("PP", "PPi"):
            assert (np.abs(m2[r[rel]] - 0.3 * CONTACT_SIZE) < 0.05).all()
            assert (m2[r[rel]] + 0.08 < m2[r["PO"]]).all()
        assert (m2[r["PO"]] < m2[r["DC"]]).all()
        # PP / PPi: mirror images told apart by who moves (q1 <- m5 subject, q2 <- m4 object)
        both = [i for i, q in enumerate(qtc) if q[0] != "0" and q[2] != "0"]
        speed_pp = np.abs(mean[r["PP"], both][..., [4, 3]])
        speed_ppi = np.abs(mean[r["PPi"], both][..., [4, 3]])
        assert (speed_pp[..., 0] > speed_pp[..., 1] + 0.05).all()
        assert (speed_ppi[..., 1] > speed_ppi[..., 0] + 0.05).all()


def test_sampled_model_is_identifiable_and_the_init_reads_the_metrics():
    """The true model decodes every relation from the metrics; the thresholds init labels contacts, rates and
    distances far better than chance (EQ, PP, PPi included), so EM starts in the right basin."""
    spec = qsrnet()
    truth = random_params(spec, 0)
    labels, metrics, _ = sample(spec, truth, 150, 100, seed=3)
    eng = engine_for(spec)
    path = np.asarray(eng.unravel(eng.viterbi(truth, metrics).states))
    for v in range(3):
        assert np.mean(path[..., v] == labels[..., v]) > 0.97
    init = threshold_pseudo_labels(spec, metrics)
    at_very_close = labels[..., 2] == 0
    for name in RCC5:
        sel = (labels[..., 0] == RCC5.index(name)) & at_very_close
        assert sel.sum() > 20, name
        assert np.mean(path[..., 0][sel] == labels[..., 0][sel]) > 0.9, name
        assert np.mean(init[..., 0][sel] == labels[..., 0][sel]) > 0.5, name
    steps = ~np.isnan(metrics[..., 2])
    assert np.mean(init[..., 1][steps] == labels[..., 1][steps]) > 0.6
    assert np.mean(init[..., 2] == labels[..., 2]) > 0.85


def test_additive_backoff_is_the_least_squares_main_effects_model():
    rng = np.random.default_rng(0)
    shape = (3, 4)
    ls = np.stack([rng.integers(0, 3, 500), rng.integers(0, 4, 500)], -1)
    ls[:200, 1] = ls[:200, 0]  # confounded: labels of the two factors co-occur
    a, b = rng.normal(size=(3, 2)), rng.normal(size=(4, 2))
    xs = 1.0 + a[ls[:, 0]] + b[ls[:, 1]] + 0.01 * rng.normal(size=(500, 2))
    design = np.concatenate([np.eye(3)[ls[:, 0]], np.eye(4)[ls[:, 1]]], -1)
    coef = np.linalg.lstsq(design, xs, rcond=None)[0]
    expected = coef[:3][:, None] + coef[3:][None]
    np.testing.assert_allclose(_additive_backoff(xs, ls, shape, xs.mean(0)), expected, atol=1e-4)
    assert not np.allclose(_marginal_backoff(xs, ls, shape), expected, atol=0.05)  # what it replaced


def _marginal_backoff(xs, ls, shape):
    mu0 = xs.mean(0)
    out = np.broadcast_to(mu0, shape + (xs.shape[1],)).copy()
    for i in range(len(shape)):
        for lab in range(shape[i]):
            idx = [slice(None)] * len(shape)
            idx[i] = lab
            out[tuple(idx)] += xs[ls[:, i] == lab].mean(0) - mu0
    return out


def test_sampled_dynamics_keep_relations_physical():
    """QTC triples whose distance symbol contradicts q1, q2 and contact far apart are rare; D follows q3."""
    from qsr_kinematics.sampling import _qtc_consistent

    spec = qsrnet()
    qtc = spec.variables[1].labels
    consistent = _qtc_consistent(qtc)
    assert consistent.sum() == 13 and not consistent[qtc.index("+,+,-")] and consistent[qtc.index("+,-,-")]
    labels, _, _ = sample(spec, random_params(spec, 1), 200, 60, seed=0)
    r, q, d = labels[..., 0], labels[..., 1], labels[..., 2]
    assert np.mean(consistent[q]) > 0.9
    assert np.mean((r >= 2) & (d > 0)) < 0.03  # EQ, PP, PPi beyond very_close
    step = np.diff(d, axis=1)
    q3 = np.array([lab[-1] for lab in qtc])[q[:, :-1]]
    assert (step[q3 == "+"] >= 0).mean() > 0.95 and (step[q3 == "-"] <= 0).mean() > 0.95


def test_init_decides_the_container_once_per_containment_episode():
    from qsr_kinematics.baseline import one_container_per_episode as _one_container_per_episode

    rcc = np.array([["DC", "PP", "PPi", "PP", "PO", "PPi", "PP"],
                    ["PP", "PPi", "DC", "PPi", "PPi", "EQ", "PP"]], dtype=object)
    m5 = np.array([[0, 0.3, 0.01, 0.0, 0, 0.01, 0.0], [np.nan, 0.0, 0, 0.4, 0.0, 0, 0.0]])
    m4 = np.array([[0, 0.0, 0.02, 0.05, 0, 0.30, 0.0], [np.nan, 0.1, 0, 0.0, 0.1, 0, 0.1]])
    out = _one_container_per_episode(rcc, m4, m5)
    # runs: (0, 1..3) subject leads -> PP; (0, 5..6) object leads -> PPi; (1, 0..1) object -> PPi;
    # (1, 3..4) subject -> PP; (1, 6) object -> PPi; other relations unchanged
    assert out.tolist() == [["DC", "PP", "PP", "PP", "PO", "PPi", "PPi"],
                            ["PPi", "PPi", "DC", "PP", "PP", "EQ", "PPi"]]
    assert _one_container_per_episode(rcc[:, :1], m4[:, :1], m5[:, :1]).tolist() == [["DC"], ["PP"]]
