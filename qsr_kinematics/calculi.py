"""Calculi: RCC-5, the paper's 3-tuple QTC and QDC; deterministic relations from the five metrics.

Metric convention (see docs/calculi.md), at step k of one ordered pair (subject 1, object 2):
  m1 = min distance between the two point sets, m2 = |c1(k) - c2(k)|,
  m3 = (m2(k) - m2(k-1)) / dt,
  m4 = (|c1(k-1) - c2(k)| - |c1(k-1) - c2(k-1)|) / dt   (object moves, subject held fixed),
  m5 = (|c1(k) - c2(k-1)| - |c1(k-1) - c2(k-1)|) / dt   (subject moves, object held fixed),
with dt = t(k) - t(k-1); the rates are NaN at the first step.
QTC symbols: q1 <- m5 (subject's motion w.r.t. the fixed object), q2 <- m4, q3 <- m3.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import QSRKError

RCC5 = ("DC", "PO", "EQ", "PP", "PPi")
RCC3 = ("DC", "PO", "PP")
QTC_SYMBOLS = ("-", "0", "+")
QTC27 = tuple(",".join(s) for s in itertools.product(QTC_SYMBOLS, repeat=3))
QDC_LABELS = ("very_close", "close", "commensurate", "far", "very_far")
QDC_BOUNDARIES = (0.5, 1.0, 1.5, 2.0)
METRICS = ("m1", "m2", "m3", "m4", "m5")


@dataclass(frozen=True)
class Thresholds:
    """Thresholds of the deterministic calculi (SI units).

    contact_distance: m1 at or below this (metres) is contact, so not DC.
    qtc_dead_zone: a rate with |rate| <= this (m/s) is the QTC symbol "0".
    qdc_boundaries / qdc_labels: D = labels[i] where boundaries[i-1] <= m2 < boundaries[i].
    containment: fraction of one object's points inside the other above which it counts as a proper part
      (used only when the containment columns are given).
    """

    contact_distance: float = 0.01
    qtc_dead_zone: float = 0.05
    qdc_boundaries: tuple[float, ...] = QDC_BOUNDARIES
    qdc_labels: tuple[str, ...] = QDC_LABELS
    containment: float = 0.9

    def __post_init__(self):
        b = tuple(float(x) for x in self.qdc_boundaries)
        if len(self.qdc_labels) != len(b) + 1:
            raise QSRKError(
                f"qdc_labels: expected {len(b) + 1} labels for {len(b)} boundaries, got {len(self.qdc_labels)}"
            )
        if any(b2 <= b1 for b1, b2 in zip(b, b[1:], strict=False)):
            raise QSRKError(f"qdc_boundaries: expected strictly increasing values, got {list(b)}")
        if self.contact_distance < 0 or self.qtc_dead_zone < 0:
            raise QSRKError("contact_distance and qtc_dead_zone must be >= 0")
        object.__setattr__(self, "qdc_boundaries", b)
        object.__setattr__(self, "qdc_labels", tuple(self.qdc_labels))


def centre_rates(t: np.ndarray, c1: np.ndarray, c2: np.ndarray, window: int = 1) -> np.ndarray:
    """m2..m5 from centre trajectories of one pair.

    t: [T] seconds, strictly increasing; c1, c2: [T, dim] centres (NaN rows = object not seen).
    Returns [T, 4] = (m2, m3, m4, m5): m2 = |c1 - c2|; rates are backward differences over `window` steps
    (1 = consecutive frames, the paper's), e.g. m3(k) = (m2(k) - m2(k-w)) / (t(k) - t(k-w)); m4 holds c1 at
    step k-w, m5 holds c2. Rates at the first `window` steps, or next to a NaN centre, are NaN.
    """
    t = np.asarray(t, dtype=float)
    c1 = np.asarray(c1, dtype=float)
    c2 = np.asarray(c2, dtype=float)
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
        raise QSRKError(f"window: expected an integer >= 1, got {window!r}")
    m2 = np.linalg.norm(c1 - c2, axis=-1)
    out = np.full((len(t), 4), np.nan)
    out[:, 0] = m2
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise QSRKError("t: expected strictly increasing times")
    w = int(window)
    if len(t) > w:
        dt = t[w:] - t[:-w]
        prev1, prev2 = c1[:-w], c2[:-w]
        d_prev = m2[:-w]
        out[w:, 1] = (m2[w:] - d_prev) / dt
        out[w:, 2] = (np.linalg.norm(prev1 - c2[w:], axis=-1) - d_prev) / dt
        out[w:, 3] = (np.linalg.norm(c1[w:] - prev2, axis=-1) - d_prev) / dt
    return out


def _sign_symbol(rate: np.ndarray, dead_zone: float) -> np.ndarray:
    rate = np.asarray(rate, dtype=float)
    sym = np.where(rate > dead_zone, "+", np.where(rate < -dead_zone, "-", "0")).astype(object)
    sym[np.isnan(rate)] = ""
    return sym


def qtc_from_rates(m3, m4, m5, dead_zone: float = Thresholds.qtc_dead_zone) -> np.ndarray:
    """QTC labels "q1,q2,q3" with q1 <- m5, q2 <- m4, q3 <- m3 ([N] object array; "" where a rate is NaN)."""
    q1, q2, q3 = (_sign_symbol(m, dead_zone) for m in (m5, m4, m3))
    missing = (q1 == "") | (q2 == "") | (q3 == "")
    lab = np.array([f"{a},{b},{c}" for a, b, c in zip(q1, q2, q3, strict=True)], dtype=object)
    lab[missing] = ""
    return lab


def qdc_from_distance(m2, boundaries=QDC_BOUNDARIES, labels=QDC_LABELS) -> np.ndarray:
    """QDC labels from the centre distance ([N] object array; "" where m2 is NaN)."""
    m2 = np.asarray(m2, dtype=float)
    idx = np.searchsorted(np.asarray(boundaries, dtype=float), m2, side="right")
    lab = np.asarray(labels, dtype=object)[np.clip(idx, 0, len(labels) - 1)]
    lab[np.isnan(m2)] = ""
    return lab


def rcc_from_metrics(m1, contact_distance: float = Thresholds.contact_distance, inside_12=None, inside_21=None,
                     containment: float = Thresholds.containment) -> np.ndarray:
    """RCC-5 labels from m1 and, optionally, containment ratios ([N] object array; "" where m1 is NaN).

    DC when m1 > contact_distance, else PO; with the ratios (share of the subject's points inside the object,
    and the converse) PP / PPi / EQ when one or both exceed `containment`.
    m1 alone cannot tell PP, PPi or EQ from PO: without ratios every contact is PO.
    """
    m1 = np.asarray(m1, dtype=float)
    lab = np.where(m1 > contact_distance, "DC", "PO").astype(object)
    if inside_12 is not None and inside_21 is not None:
        a = np.asarray(inside_12, dtype=float) >= containment
        b = np.asarray(inside_21, dtype=float) >= containment
        touching = m1 <= contact_distance
        lab[touching & a & ~b] = "PP"
        lab[touching & b & ~a] = "PPi"
        lab[touching & a & b] = "EQ"
    lab[np.isnan(m1)] = ""
    return lab


def rcc_from_centre_distance(m1, m2, m4, m5, contact_distance: float = Thresholds.contact_distance,
                             equal_distance: float = 0.04, inside_distance: float = 0.15) -> np.ndarray:
    """RCC-5 labels from m1, m2 and the rates m4, m5 alone, without containment ratios ([N] object array;
    "" where m1 or m2 is NaN): a heuristic for unlabelled data (e.g. the start of EM), not a calculus.

    DC when m1 > contact_distance. In contact: EQ when the centres (nearly) coincide, m2 <= equal_distance;
    a proper part when one centre lies well inside the other object, m2 <= inside_distance (metres; the
    defaults suit kitchen objects of 10-40 cm); PO otherwise. PP and PPi are mirror images, so no distance
    tells them apart: the contained object is taken to be the one that moves (a spoon in a pot), PP (subject
    inside) when |m5| >= |m4| (the subject's own rate dominates), PPi otherwise; NaN rates count as 0.
    """
    if not 0 <= equal_distance <= inside_distance:
        raise QSRKError(f"expected 0 <= equal_distance <= inside_distance, got {equal_distance}, {inside_distance}")
    m1, m2 = np.asarray(m1, dtype=float), np.asarray(m2, dtype=float)
    subject_rate = np.nan_to_num(np.abs(np.asarray(m5, dtype=float)))
    object_rate = np.nan_to_num(np.abs(np.asarray(m4, dtype=float)))
    lab = np.where(m1 > contact_distance, "DC", "PO").astype(object)
    touching = m1 <= contact_distance
    inside = touching & (m2 <= inside_distance)
    lab[inside & (subject_rate >= object_rate)] = "PP"
    lab[inside & (subject_rate < object_rate)] = "PPi"
    lab[touching & (m2 <= equal_distance)] = "EQ"
    lab[np.isnan(m1) | np.isnan(m2)] = ""
    return lab


def dead_zone_from_rates(rates, floor: float = Thresholds.qtc_dead_zone, iterations: int = 100) -> float:
    """A QTC dead zone fitted to rates (any shape, NaN ignored): 2-means on |rate|, i.e. the midpoint between
    the mean speed of the still steps and that of the moving ones, and at least `floor`.

    A still object's rate is sensor noise and a moving one's its speed, so the midpoint separates the two when
    both occur; with no motion at all the split falls inside the noise, hence the floor.
    """
    x = np.abs(np.asarray(rates, dtype=float))
    x = x[np.isfinite(x)]
    if x.size < 2:
        return float(floor)
    zone = float(np.median(x))
    for _ in range(iterations):
        still, moving = x[x <= zone], x[x > zone]
        if still.size == 0 or moving.size == 0:
            break
        new = 0.5 * (still.mean() + moving.mean())
        if abs(new - zone) <= 1e-9:
            break
        zone = float(new)
    return max(zone, float(floor))


def threshold_labels(metrics: np.ndarray, thresholds: Thresholds | None = None) -> dict[str, np.ndarray]:
    """The deterministic "thresholds" baseline: {"rcc", "qtc", "qdc"} label arrays from metrics [N, 5]."""
    th = thresholds or Thresholds()
    m = np.asarray(metrics, dtype=float)
    if m.ndim != 2 or m.shape[1] < 5:
        raise QSRKError(f"metrics: expected shape [N, 5] (m1..m5), got {list(m.shape)}")
    return {
        "rcc": rcc_from_metrics(m[:, 0], th.contact_distance),
        "qtc": qtc_from_rates(m[:, 2], m[:, 3], m[:, 4], th.qtc_dead_zone),
        "qdc": qdc_from_distance(m[:, 1], th.qdc_boundaries, th.qdc_labels),
    }
