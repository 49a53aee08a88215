"""A data-driven start for EM: per variable, k-means on the metrics that depend on it.

For a variable v with n labels, the metrics are those of the observation groups whose `given` names v (in the
order the groups name them), standardised (z = (m - mean) / std over the complete steps). Seeded k-means
(k-means++ seeding, Lloyd's iterations; centres fitted on at most MAX_FIT_STEPS steps drawn with the seed)
splits the steps into n clusters; the cluster whose centre has the i-th smallest first metric gets labels[i],
so the labelling is deterministic. Steps with some metrics missing go to the nearest centre over the metrics
they have; steps with none are unlabelled (-1). A variable that no group observes gets random labels (seeded).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..spec import ModelSpec

MAX_FIT_STEPS = 20000  # centres from a sample: Lloyd's cost is steps x k x metrics per iteration


def kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = 100) -> np.ndarray:
    """Centres [k, D] of the rows of x [N, D] (finite, N >= 1): k-means++ seeding then Lloyd's iterations
    until no assignment changes; an empty cluster keeps its centre."""
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):  # k-means++: the next centre drawn with probability ~ squared distance to the nearest
        d2 = np.min(((x[:, None, :] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        total = d2.sum()
        centres.append(x[rng.choice(len(x), p=d2 / total)] if total > 0 else x[rng.integers(len(x))])
    centres = np.asarray(centres, dtype=float)
    assign = None
    for _ in range(iterations):
        new = _nearest(x, centres)
        if assign is not None and np.array_equal(new, assign):
            break
        assign = new
        for c in range(k):
            members = x[assign == c]
            if len(members):
                centres[c] = members.mean(0)
    return centres


def _nearest(x: np.ndarray, centres: np.ndarray, rows: int = 65536) -> np.ndarray:
    """[N] index of the nearest centre over each row's finite entries (-1 for a row with none); in blocks of
    `rows` rows, so the [rows, k, D] differences stay small."""
    out = np.empty(len(x), np.int64)
    for start in range(0, len(x), rows):
        block = x[start:start + rows]
        seen = np.isfinite(block)
        diff = np.where(seen[:, None, :], block[:, None, :] - centres[None], 0.0)
        out[start:start + rows] = np.where(seen.any(-1), np.argmin((diff ** 2).sum(-1), axis=1), -1)
    return out


def variable_metrics(spec: ModelSpec, name: str) -> tuple[str, ...]:
    """The metric columns of the observation groups that depend on variable `name`, in order of mention."""
    return tuple(dict.fromkeys(m for g in spec.observations if name in g.given for m in g.metrics))


def kmeans_pseudo_labels(spec: ModelSpec, metrics: np.ndarray, variables: Sequence[str] | None = None,
                         seed: int = 0) -> np.ndarray:
    """labels [B, T, V] int32 from metrics [B, T, M] (spec.metric_columns; NaN = missing or padding): k-means
    labels (module docstring) for `variables` (default all), -1 for the others."""
    m = np.asarray(metrics, dtype=float)
    b, t_len = m.shape[:2]
    cols = spec.metric_columns
    out = np.full((b, t_len, len(spec.variables)), -1, np.int32)
    for v, var in enumerate(spec.variables):
        if variables is not None and var.name not in variables:
            continue
        rng = np.random.default_rng([seed, v])
        names = variable_metrics(spec, var.name)
        if not names:
            out[..., v] = rng.integers(0, len(var.labels), size=(b, t_len))
            continue
        x = m[..., [cols.index(c) for c in names]].reshape(-1, len(names))
        complete = np.isfinite(x).all(-1)
        if not complete.any():
            continue
        mean, std = x[complete].mean(0), x[complete].std(0)
        z = (x - mean) / np.where(std > 0, std, 1.0)
        fit_rows = np.flatnonzero(complete)
        if len(fit_rows) > MAX_FIT_STEPS:
            fit_rows = np.sort(rng.choice(fit_rows, MAX_FIT_STEPS, replace=False))
        centres = kmeans(z[fit_rows], len(var.labels), int(rng.integers(2 ** 31)))
        rank = np.empty(len(centres), np.int32)
        rank[np.argsort(centres[:, 0], kind="stable")] = np.arange(len(centres))
        cluster = _nearest(z, centres)
        out[..., v] = np.where(cluster >= 0, rank[np.maximum(cluster, 0)], -1).reshape(b, t_len)
    return out
