"""Fitting in standardised units: each metric column z = (x - loc) / scale while an estimator runs.

Why: the estimators hold constants that are plain numbers (the supervised covariance floor, the priors' variance
floor, the gradient's jitter) and float32 arithmetic; on standardised data they mean the same thing whatever the
table's units (metres, pixels, pixels per second side by side), so the same data in other units gives the same
labels, and the fitted params moved back to the user's units (params_to_user) are the same params rescaled.

loc, scale per column (robust_location_scale): the median and 1.4826 x the median absolute deviation (MAD; the
standard deviation for Gaussian data). Robust because real tables carry glitches (a lost track's 1e4-pixel jump)
that would inflate a standard deviation and make every floor relative to the glitch rather than to the data.
When more than half the values are tied (a gap m1 that is 0 in every contact) the MAD is 0; then
sqrt(pi / 2) x the mean absolute deviation from the median (also the standard deviation for Gaussian data).
A column with no spread at all cannot be standardised and has no Gaussian to learn: QSRKError naming it.
Spherical groups (one variance sigma^2 I for all their metrics) share one scale, the root mean square of their
metrics' scales, so that sigma^2 I stays spherical in both units.

Observation params move between units per group kind through one function, transform_group (x' = a x + b per
metric); observation_mean_std summarises any kind for `qsrk show`. A new group kind adds a branch to each.

Rank: check_metric_rank refuses, before any estimator runs, a full or tied group whose metrics are (nearly)
linearly dependent on the rows where all of them are observed (metric_dependence formats the dependence).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np

from ..errors import QSRKError
from ..params import (
    Gaussian,
    Mixture,
    Params,
    StudentT,
    Threshold,
    component_shape,
    full_covariance,
    group_config_shape,
)
from ..spec import ModelSpec

MAD_TO_STD = 1.482602218505602      # 1 / Phi^-1(3/4): MAD -> standard deviation for Gaussian data
MEAN_ABS_TO_STD = float(np.sqrt(np.pi / 2.0))  # E|x - mu| = sigma sqrt(2 / pi) for Gaussian data
MAX_SCALING_VALUES = 1_000_000      # values per column kept to compute loc and scale (a streamed table is thinned)
# A full / tied group is refused when the smallest eigenvalue of its metrics' correlation matrix is below this:
# some combination of them keeps less than 0.1 % of their standard deviation, far below the supervised
# covariance floor (1 % of each metric's scale), so a Gaussian over them is (nearly) singular in float32.
RANK_TOLERANCE = 1e-6


class ColumnScaling(NamedTuple):
    """Per metric column (spec.metric_columns order) z = (x - loc) / scale; loc, scale [M] float64."""

    columns: tuple[str, ...]
    loc: np.ndarray
    scale: np.ndarray

    def to_info(self) -> dict:
        """{column: {"loc": .., "scale": ..}} for model.info (JSON)."""
        return {c: {"loc": float(lo), "scale": float(s)} for c, lo, s in zip(self.columns, self.loc, self.scale,
                                                                          strict=True)}

    def for_group(self, spec: ModelSpec, g: int) -> tuple[np.ndarray, np.ndarray]:
        """(loc [d], scale [d]) of group g's metrics."""
        idx = [self.columns.index(m) for m in spec.observations[g].metrics]
        return self.loc[idx], self.scale[idx]


def scaling_from_info(spec: ModelSpec, info: dict) -> ColumnScaling:
    """The ColumnScaling a fit stored in model.info["metric_scaling"]."""
    stored = info.get("metric_scaling")
    if not isinstance(stored, dict) or any(c not in stored for c in spec.metric_columns):
        raise QSRKError(f"info.metric_scaling: expected loc and scale for columns {list(spec.metric_columns)}, "
                        f"got {stored!r}")
    cols = tuple(spec.metric_columns)
    return ColumnScaling(cols, np.array([stored[c]["loc"] for c in cols], np.float64),
                         np.array([stored[c]["scale"] for c in cols], np.float64))


def robust_location_scale(values: np.ndarray) -> tuple[float, float]:
    """(median, robust scale) of finite values [N] (see the module docstring); scale 0 = no spread."""
    x = np.asarray(values, np.float64)
    loc = float(np.median(x))
    dev = np.abs(x - loc)
    scale = MAD_TO_STD * float(np.median(dev))
    if scale <= 0:  # more than half the values tied at the median
        scale = MEAN_ABS_TO_STD * float(dev.mean())
    return loc, scale


def _valid_rows(chunk) -> np.ndarray:
    """[B, T] bool: the steps within each sequence's length."""
    t_len = chunk.metrics.shape[1]
    return np.arange(t_len)[None, :] < np.asarray(chunk.lengths)[:, None]


def column_scaling(spec: ModelSpec, source: Callable[[], Iterable], source_name: str = "tracks",
                   max_values: int = MAX_SCALING_VALUES) -> ColumnScaling:
    """loc and scale of every spec metric column from the observed values of one pass over `source` (chunks of
    metrics [B, T, M] in spec.metric_columns order). A column with more than max_values values is thinned to
    every k-th value (k a power of 2; positions, not values, decide, so rescaled data thins alike)."""
    cols = tuple(spec.metric_columns)
    kept: list[list[np.ndarray]] = [[] for _ in cols]
    counts = np.zeros(len(cols), np.int64)
    strides = np.ones(len(cols), np.int64)
    for chunk in source():
        m = np.asarray(chunk.metrics, np.float64)[_valid_rows(chunk)]
        for j in range(len(cols)):
            x = m[:, j]
            x = x[np.isfinite(x)][::strides[j]]
            kept[j].append(x)
            counts[j] += len(x)
            while counts[j] > max_values:  # halve what is kept, and keep every other value from now on
                kept[j] = [np.concatenate(kept[j])[::2]]
                counts[j] = len(kept[j][0])
                strides[j] *= 2
    loc, scale = np.zeros(len(cols)), np.zeros(len(cols))
    for j, c in enumerate(cols):
        x = np.concatenate(kept[j]) if kept[j] else np.zeros(0)
        if len(x) == 0:
            raise QSRKError(f"{source_name}: column {c!r} is all NaN; expected at least one observed value to "
                            "learn its Gaussian")
        loc[j], scale[j] = robust_location_scale(x)
        if not scale[j] > 0:
            raise QSRKError(f"{source_name}: column {c!r} has no spread (every observed value is {loc[j]:.6g}); "
                            "expected varying values: a constant metric tells no relation apart, drop it from the "
                            "spec's observation groups")
    return ColumnScaling(cols, loc, _shared_spherical_scales(spec, cols, scale))


def _shared_spherical_scales(spec: ModelSpec, cols: tuple[str, ...], scale: np.ndarray) -> np.ndarray:
    """scale with the metrics of each spherical group (joined where groups share metrics) set to their root
    mean square scale, so a spherical covariance stays spherical in standardised units."""
    parent = list(range(len(cols)))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for group in spec.observations:
        if group.covariance == "spherical":
            first = root(cols.index(group.metrics[0]))
            for m in group.metrics[1:]:
                parent[root(cols.index(m))] = first
    out = scale.copy()
    roots = np.array([root(i) for i in range(len(cols))])
    for r in np.unique(roots):
        members = roots == r
        if members.sum() > 1:
            out[members] = np.sqrt(np.mean(scale[members] ** 2))
    return out


def standardise_metrics(scaling: ColumnScaling, metrics: np.ndarray) -> np.ndarray:
    """metrics [..., M] (user units, NaN missing) -> (metrics - loc) / scale, float32 (computed in float64)."""
    return ((np.asarray(metrics, np.float64) - scaling.loc) / scaling.scale).astype(np.float32)


def standardised_source(source: Callable[[], Iterable], scaling: ColumnScaling) -> Callable[[], Iterable]:
    """A re-iterable source yielding `source`'s chunks with standardised metrics (lengths, labels as they are)."""

    def chunks():
        for chunk in source():
            yield chunk._replace(metrics=standardise_metrics(scaling, chunk.metrics))

    return chunks


# ---- params between units -----------------------------------------------------------------------------------
def transform_group(params, kind: str, a: np.ndarray, b: np.ndarray, where: str = "observations"):
    """One group's params under the per-metric affine map x' = a x + b (a, b [d]); kind: the group's covariance.

    Gaussian: mean' = a mean + b; full / tied cov'_ij = a_i a_j cov_ij; diag cov'_j = a_j^2 cov_j; spherical
    cov' = a^2 cov (a is one number there: spherical groups share one scale).
    """
    if isinstance(params, Threshold):  # one metric: boundaries move with it, sigma and tails scale (a > 0)
        scale = float(np.asarray(a).reshape(-1)[0])
        shift = float(np.asarray(b).reshape(-1)[0])
        return params._replace(  # the outlier share and scale are unit-free
            boundaries=(np.asarray(params.boundaries, np.float64) * scale + shift).astype(np.float32),
            sigma=np.float32(np.asarray(params.sigma, np.float64) * scale),
            tails=(np.asarray(params.tails, np.float64) * scale).astype(np.float32))
    if isinstance(params, StudentT | Mixture):  # location-scale families: the Gaussian rules on mean and cov
        moved = transform_group(Gaussian(params.mean, params.cov), kind, a, b, where)
        return params._replace(mean=moved.mean, cov=moved.cov)
    if isinstance(params, Gaussian):
        mean = np.asarray(params.mean, np.float64) * a + b
        cov = np.asarray(params.cov, np.float64)
        if kind in ("full", "tied"):
            cov = cov * a[:, None] * a[None, :]
        elif kind == "diag":
            cov = cov * a**2
        elif kind == "spherical":
            if not np.allclose(a, a[0], rtol=1e-12, atol=0.0):
                raise QSRKError(f"{where}: a spherical covariance needs one scale for all its metrics, got {a}")
            cov = cov * a[0] ** 2
        else:
            raise QSRKError(f"{where}: unknown covariance kind {kind!r}")
        dtype = np.asarray(params.mean).dtype
        return Gaussian(mean.astype(dtype), cov.astype(np.asarray(params.cov).dtype))
    raise QSRKError(f"{where}: no unit transform for observation params of type {type(params).__name__}; "
                    "expected Gaussian (add the kind to learning.standardise.transform_group)")


def _transform_params(spec: ModelSpec, params: Params, scaling: ColumnScaling, to_standard: bool) -> Params:
    groups = []
    for g, (group, gp) in enumerate(zip(spec.observations, params.observations, strict=True)):
        loc, scale = scaling.for_group(spec, g)
        a, b = (1.0 / scale, -loc / scale) if to_standard else (scale, loc)
        groups.append(transform_group(gp, group.covariance, a, b, f"observations[{group.name}]"))
    return params._replace(observations=tuple(groups))


def spec_to_standard(spec: ModelSpec, scaling: ColumnScaling) -> ModelSpec:
    """The spec the estimators see: threshold groups' rule boundaries in standardised units (what the
    standardised params hold); every other field as it is."""
    import dataclasses

    groups = []
    for g, group in enumerate(spec.observations):
        if group.kind == "threshold":
            loc, scale = scaling.for_group(spec, g)
            rule = dataclasses.replace(group.rule, boundaries=tuple(
                (np.asarray(group.rule.boundaries, np.float64) - loc[0]) / scale[0]))
            group = dataclasses.replace(group, rule=rule)
        groups.append(group)
    return dataclasses.replace(spec, observations=tuple(groups)) if groups != list(spec.observations) else spec


def params_to_standard(spec: ModelSpec, params: Params, scaling: ColumnScaling) -> Params:
    """Params in the user's units -> the same model over standardised metrics (CPTs unchanged)."""
    return _transform_params(spec, params, scaling, True)


def params_to_user(spec: ModelSpec, params: Params, scaling: ColumnScaling,
                   user_spec: ModelSpec | None = None) -> Params:
    """Params over standardised metrics -> the same model in the user's units (inverse of params_to_standard).

    user_spec: the spec in the user's units; its fixed (not fitted) threshold boundaries are then copied as
    they are instead of moved back through float32 standardisation (QDC's 0.5 m came back as 0.499986)."""
    params = _transform_params(spec, params, scaling, False)
    if user_spec is None:
        return params
    groups = tuple(gp._replace(boundaries=np.asarray(group.rule.boundaries, np.float32))
                   if group.kind == "threshold" and not group.fit_boundaries else gp
                   for group, gp in zip(user_spec.observations, params.observations, strict=True))
    return params._replace(observations=groups)


def observation_mean_std(spec: ModelSpec, g: int, params) -> tuple[np.ndarray, np.ndarray] | None:
    """Group g's per-configuration mean and standard deviation of each metric, ([*given, d], [*given, d]);
    None for a kind without a summary."""
    group = spec.observations[g]
    if isinstance(params, StudentT) and np.all(np.asarray(params.dof) > 2):  # var = scale^2 nu / (nu - 2)
        mean, std = observation_mean_std(spec, g, Gaussian(params.mean, params.cov))
        nu = np.asarray(params.dof, np.float64)[..., None]
        return mean, std * np.sqrt(nu / (nu - 2))
    if isinstance(params, Mixture):  # the mixture's own mean and spread (law of total variance)
        d, comp = len(group.metrics), component_shape(spec, g)
        full = np.asarray(full_covariance(group.covariance, np.asarray(params.cov, np.float64), comp, d))
        var = np.diagonal(np.broadcast_to(full, comp + (d, d)), axis1=-2, axis2=-1)
        w = np.asarray(params.weights, np.float64)[..., None]
        mu = np.asarray(params.mean, np.float64)
        mean = np.sum(w * mu, axis=-2)
        return mean, np.sqrt(np.sum(w * (var + (mu - mean[..., None, :]) ** 2), axis=-2))
    if isinstance(params, Gaussian):
        d, cfg = len(group.metrics), group_config_shape(spec, g)
        full = np.asarray(full_covariance(group.covariance, np.asarray(params.cov, np.float64), cfg, d))
        std = np.sqrt(np.diagonal(np.broadcast_to(full, cfg + (d, d)), axis1=-2, axis2=-1))
        return np.asarray(params.mean, np.float64), std
    return None


# ---- rank ---------------------------------------------------------------------------------------------------
def metric_dependence(names, cov: np.ndarray, mean: np.ndarray | None = None) -> tuple[float, str]:
    """The (near) linear dependence of metrics `names` under covariance cov [d, d] (any units):
    (smallest eigenvalue of the correlation matrix, 'm3 - m4 - m5 ~ 0'). Coefficients are in the metrics'
    own units, scaled so the largest is 1; a metric whose coefficient is under 5 % of the largest in
    correlation units is left out. `mean` [d] gives the constant (0 without it)."""
    cov = np.asarray(cov, np.float64)
    sd = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
    if np.any(sd == 0):
        flat = [n for n, s in zip(names, sd, strict=True) if s == 0]
        return 0.0, f"{' and '.join(flat)} with no spread"
    w, v = np.linalg.eigh(cov / np.outer(sd, sd))
    vec = v[:, 0]
    involved = np.abs(vec) > 0.05 * np.abs(vec).max()
    coef = np.where(involved, vec / sd, 0.0)
    coef = coef / np.abs(coef).max()
    coef = -coef if coef[np.flatnonzero(coef)[0]] < 0 else coef  # the first metric named with a plus sign
    terms = []
    for c, n in zip(coef, names, strict=True):
        if c == 0:
            continue
        sign = "-" if c < 0 else "+"
        mag = "" if np.isclose(abs(c), 1.0, rtol=1e-3) else f"{abs(c):.3g} "
        terms.append(f"{sign} {mag}{n}")
    text = " ".join(terms)
    text = text[2:]  # the first term is positive
    const = 0.0 if mean is None else float(coef @ np.asarray(mean, np.float64))
    spread = float(np.abs(coef) @ sd)
    const_text = "0" if abs(const) <= 1e-6 * spread else f"{const:.4g}"
    return float(w[0]), f"{text} ~ {const_text}"


def check_metric_rank(spec: ModelSpec, source: Callable[[], Iterable], scaling: ColumnScaling,
                      source_name: str = "tracks", tol: float = RANK_TOLERANCE) -> None:
    """QSRKError for the first full or tied group whose metrics are (nearly) linearly dependent on the rows of
    `source` (user units) where all its metrics are observed, judged on the standardised rows: the smallest
    eigenvalue of their correlation matrix below tol. Diag and spherical groups have no correlations to fit
    and are not checked. One pass; centred moments are merged chunk by chunk (no cancellation)."""
    groups = [g for g, group in enumerate(spec.observations) if group.covariance in ("full", "tied")
              and len(group.metrics) > 1]
    if not groups:
        return
    cols = spec.metric_columns
    acc = {g: (0, None, None) for g in groups}  # (n, mean [d], centred scatter [d, d])
    for chunk in source():
        z = standardise_metrics(scaling, chunk.metrics).astype(np.float64)[_valid_rows(chunk)]
        for g in groups:
            x = z[:, [cols.index(m) for m in spec.observations[g].metrics]]
            x = x[np.isfinite(x).all(-1)]
            if not len(x):
                continue
            n_b, mean_b = len(x), x.mean(0)
            scatter_b = (x - mean_b).T @ (x - mean_b)
            n_a, mean_a, scatter_a = acc[g]
            if n_a == 0:
                acc[g] = (n_b, mean_b, scatter_b)
                continue
            delta = mean_b - mean_a
            n = n_a + n_b
            acc[g] = (n, mean_a + delta * n_b / n, scatter_a + scatter_b + np.outer(delta, delta) * n_a * n_b / n)
    for g in groups:
        group = spec.observations[g]
        n, mean, scatter = acc[g]
        if n < 2:
            continue  # too few complete rows: fit_supervised / the E-step say so in their own words
        loc, scale = scaling.for_group(spec, g)
        user_cov = scatter / (n - 1) * np.outer(scale, scale)
        smallest, dependence = metric_dependence(group.metrics, user_cov, mean * scale + loc)
        if smallest < tol:
            kept = np.sqrt(max(smallest, 0.0)) * 100
            raise QSRKError(
                f"{source_name}: observation group {group.name!r} ({group.covariance} covariance): its metrics are "
                f"(nearly) linearly dependent on the {n} rows where all are observed: {dependence} (it keeps "
                f"{kept:.2g} % of their standard deviation; expected at least {np.sqrt(tol) * 100:.2g} %), so "
                "their Gaussian has a (nearly) singular covariance; drop one of those metrics from the group, or "
                "declare the group's covariance 'diag'")
