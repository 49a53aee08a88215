"""Exact ground truth of the 20 pairs of the paper's Table I, from the solids (not from images).

Per pair (subject 1, object 2) and frame:
  m1 = surface distance of the two solids (0 when touching or overlapping),
  m2..m5 = calculi.centre_rates of the solids' volume centroids (backward differences, NaN at the first step),
  RCC-5 = calculi.rcc_from_metrics(m1, inside ratios 0 or 1, containment 1): DC if m1 > contact_distance; else
         EQ if each lies inside the other, PP if 1 lies inside 2, PPi if 2 lies inside 1, PO otherwise. The
         refrigerator's region includes its interior,
  QTC = calculi.qtc_from_rates(m3, m4, m5, qtc_dead_zone) ("" at the first step), QDC = qdc_from_distance(m2).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from perception.pairs import PAPER_PAIRS
from qsr_kinematics.calculi import (
    Thresholds,
    centre_rates,
    qdc_from_distance,
    qtc_from_rates,
    rcc_from_metrics,
)

from . import scene as S
from .geometry import solid_centroid, solid_distance, solid_inside

PAIRS = PAPER_PAIRS  # Table I of the paper (one definition, in perception.pairs)
TRACKED = ("human", "hand", "refrigerator", "dining_table", *S.ITEMS)


def solids_at(states: dict, parts: dict) -> dict[str, tuple]:
    """The tracked solids with piece fields [T] at the sampled states (see activities.sample)."""
    T = len(states["t"])
    zero = np.zeros(T)
    tx, ty, tyaw = states["torso"].T
    hx, hy, hz = states["hand"].T
    out = {
        "human": S.solid(S.TORSO_GT, tx, ty, zero, tyaw),
        "hand": S.solid(S.HAND_GT, hx, hy, hz, zero),
        "refrigerator": S.solid(S.FRIDGE_BODY_GT, zero, zero, zero, zero)
        + S.solid(S.DOOR_PARTS, zero + S.HINGE[0], zero + S.HINGE[1], zero, S.door_yaw(states["door"])),
        "dining_table": S.solid(S.table_parts(), zero, zero, zero, zero),
    }
    for name in S.ITEMS:
        x, y, z, yaw = states[name].T
        out[name] = S.solid(parts[name], x, y, z, yaw)
    return out


def pair_truth(t: np.ndarray, a: tuple, b: tuple, th: Thresholds) -> dict[str, np.ndarray]:
    """Exact metrics m1..m5 [T] and labels rcc, qtc, qdc [T] of one ordered pair of solids."""
    m1 = solid_distance(a, b)
    rates = centre_rates(t, solid_centroid(a), solid_centroid(b))
    out = {"m1": m1, "m2": rates[:, 0], "m3": rates[:, 1], "m4": rates[:, 2], "m5": rates[:, 3]}
    # exact containment is a share of 1 (all of the solid inside the other): the calculi's rule at containment 1
    out["rcc"] = rcc_from_metrics(m1, th.contact_distance, np.asarray(solid_inside(a, b), dtype=float),
                                  np.asarray(solid_inside(b, a), dtype=float), containment=1.0)
    out["qtc"] = qtc_from_rates(out["m3"], out["m4"], out["m5"], th.qtc_dead_zone)
    out["qdc"] = qdc_from_distance(out["m2"], th.qdc_boundaries, th.qdc_labels)
    return out


def tracks_table(sequence: str, states: dict, parts: dict, thresholds: Thresholds | None = None) -> pd.DataFrame:
    """The metric-track table of the 20 pairs (long format, time-major: frame, then the pairs in Table I order).

    Columns: sequence, frame, t, subject, object, m1..m5, rcc, qtc, qdc."""
    th = thresholds or Thresholds()
    t = np.asarray(states["t"], dtype=float)
    solids = solids_at(states, parts)
    T, P = len(t), len(PAIRS)
    cols: dict[str, np.ndarray] = {}
    per_pair = [pair_truth(t, solids[s], solids[o], th) for s, o in PAIRS]
    for key in ("m1", "m2", "m3", "m4", "m5", "rcc", "qtc", "qdc"):
        cols[key] = np.stack([p[key] for p in per_pair], axis=1).reshape(T * P)
    df = pd.DataFrame({
        "sequence": np.full(T * P, sequence, dtype=object),
        "frame": np.repeat(np.arange(T), P).astype(np.int64),
        "t": np.repeat(t, P),
        "subject": np.tile(np.array([s for s, _ in PAIRS], dtype=object), T),
        "object": np.tile(np.array([o for _, o in PAIRS], dtype=object), T),
    })
    for key in ("m1", "m2", "m3", "m4", "m5"):
        df[key] = cols[key].astype(float)
    for key in ("rcc", "qtc", "qdc"):
        df[key] = cols[key].astype(str)
    return df


def centres(states: dict, parts: dict) -> dict[str, np.ndarray]:
    """Volume centroids [T, 3] of the tracked solids."""
    return {k: solid_centroid(v) for k, v in solids_at(states, parts).items()}
