"""Qualitative distance `argd` (QSRlib's qsr_arg_relations_distance): user labels with distance thresholds.

Rule: sort the labels by threshold; the relation is the first label with d <= threshold, and past the
largest threshold the label with the largest threshold. d is the centre distance in 2-D or 3-D.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..errors import QSRKError


def sorted_thresholds(relations_and_values: Mapping[str, float]) -> tuple[tuple[str, ...], np.ndarray]:
    """(labels, thresholds) sorted by threshold, as QSRlib does; checks the mapping's types."""
    if not isinstance(relations_and_values, Mapping) or not relations_and_values:
        raise QSRKError(f"argd: expected a non-empty mapping label -> threshold, got {relations_and_values!r}")
    items = []
    for k, v in relations_and_values.items():
        if not isinstance(k, str) or not k:
            raise QSRKError(f"argd: expected non-empty string labels, got {k!r}")
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
            raise QSRKError(f"argd: threshold of {k!r}: expected a number, got {v!r}")
        items.append((k, float(v)))
    # Python's sort is stable, so equal thresholds keep the user's order, like QSRlib's sorted(items).
    items.sort(key=lambda kv: kv[1])
    return tuple(k for k, _ in items), np.array([v for _, v in items])


def argd_codes(distance: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Index [...] of the first sorted threshold with d <= threshold, clipped to the last one.

    distance: [...] (e.g. [frames, pairs]); thresholds: [L] sorted ascending.
    """
    idx = np.searchsorted(np.asarray(thresholds, dtype=float), np.asarray(distance, dtype=float), side="left")
    return np.minimum(idx, len(thresholds) - 1)


def argd_pairs(centres: np.ndarray, pairs: np.ndarray, relations_and_values: Mapping[str, float]) -> np.ndarray:
    """argd labels [frames, pairs] (object array) from centres [frames, objects, D] and pairs [P, 2]."""
    labels, thr = sorted_thresholds(relations_and_values)
    c = np.asarray(centres, dtype=float)
    diff = c[:, pairs[:, 0]] - c[:, pairs[:, 1]]
    # Same expression as QSRlib: sqrt of the sum of squared coordinate differences.
    d = np.sqrt(np.sum(np.square(diff), axis=-1))
    return np.asarray(labels, dtype=object)[argd_codes(d, thr)]


def parse_argd(spec: str) -> dict[str, float]:
    """"close=10,near=20" -> {"close": 10.0, "near": 20.0} (the CLI's --argd)."""
    out: dict[str, float] = {}
    for part in str(spec).split(","):
        label, sep, value = part.strip().partition("=")
        label, value = label.strip(), value.strip()
        if not sep or not label or not value:
            raise QSRKError(f"--argd: expected label=threshold[,label=threshold...], got {part!r} in {spec!r}")
        try:
            v = float(value)
        except ValueError as exc:
            raise QSRKError(f"--argd: threshold of {label!r}: expected a number, got {value!r}") from exc
        if math.isnan(v):
            raise QSRKError(f"--argd: threshold of {label!r}: expected a number, got {value!r}")
        if label in out:
            raise QSRKError(f"--argd: label {label!r} given twice in {spec!r}")
        out[label] = v
    return out
