import numpy as np
import pytest

from qsr_kinematics.calculi import (
    QTC27,
    Thresholds,
    centre_rates,
    qdc_from_distance,
    qtc_from_rates,
    rcc_from_metrics,
    threshold_labels,
)
from qsr_kinematics.errors import QSRKError


def test_centre_rates_known_values():
    t = np.array([0.0, 0.5, 1.0])
    c1 = np.array([[0.0, 0, 0], [0.5, 0, 0], [0.5, 0, 0]])  # subject approaches, then stops
    c2 = np.array([[2.0, 0, 0], [2.0, 0, 0], [2.0, 1.5, 0]])  # object still, then moves sideways
    r = centre_rates(t, c1, c2)
    assert np.isnan(r[0, 1:]).all() and r[0, 0] == 2.0
    np.testing.assert_allclose(r[1], [1.5, -1.0, 0.0, -1.0])  # m3 = dm2/dt, m4 = object moves: 0, m5 = -1
    d2 = np.hypot(1.5, 1.5)
    np.testing.assert_allclose(r[2], [d2, (d2 - 1.5) / 0.5, (d2 - 1.5) / 0.5, 0.0])


def test_qtc_symbols_follow_m5_m4_m3_with_dead_zone():
    lab = qtc_from_rates(m3=np.array([-0.3, 0.01, np.nan]), m4=np.array([0.2, -0.04, 0.0]),
                         m5=np.array([-0.2, 0.06, 0.0]), dead_zone=0.05)
    assert list(lab) == ["-,+,-", "+,0,0", ""]
    assert set(QTC27) >= set(lab[:2]) and len(QTC27) == 27


def test_qdc_boundaries_are_half_open():
    lab = qdc_from_distance(np.array([0.0, 0.4999, 0.5, 1.0, 1.99, 2.0, 9.0, np.nan]))
    assert list(lab) == ["very_close", "very_close", "close", "commensurate", "far", "very_far", "very_far", ""]


def test_rcc_from_metrics_with_and_without_containment():
    m1 = np.array([0.5, 0.005, 0.0, 0.0, 0.0, np.nan])
    assert list(rcc_from_metrics(m1)) == ["DC", "PO", "PO", "PO", "PO", ""]
    lab = rcc_from_metrics(m1, inside_12=np.array([0, 0.1, 0.95, 0.2, 0.99, 0]),
                           inside_21=np.array([0, 0.1, 0.1, 0.95, 0.99, 0]))
    assert list(lab) == ["DC", "PO", "PP", "PPi", "EQ", ""]


def test_threshold_labels_and_validation():
    m = np.array([[1.0, 1.2, -0.2, 0.0, 0.3]])
    out = threshold_labels(m)
    assert out["rcc"][0] == "DC" and out["qtc"][0] == "+,0,-" and out["qdc"][0] == "commensurate"
    with pytest.raises(QSRKError, match="qdc_labels"):
        Thresholds(qdc_boundaries=(1.0,), qdc_labels=("a",))
    with pytest.raises(QSRKError, match="strictly increasing"):
        Thresholds(qdc_boundaries=(1.0, 0.5), qdc_labels=("a", "b", "c"))
    with pytest.raises(QSRKError, match="shape"):
        threshold_labels(np.zeros((3, 2)))
