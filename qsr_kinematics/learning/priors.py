"""Conjugate priors for a spec's parameters, their exact log densities (numpyro) and MAP M-steps.

CPT rows and initial tables:  T_v(. | pa) ~ Dirichlet(1 + a) over the row's allowed entries (structural zeros
  excluded), so the MAP row is (N(pa, .) + a) / (N(pa) + a n_allowed).
Gaussians (per group, hyperparameters mu0 [d], var0 [d] from the data, fixed during a fit):
  full       Sigma_s ~ IW(Psi, nu),  mean_s | Sigma_s ~ N(mu0, Sigma_s / kappa)
  tied       Sigma   ~ IW(Psi, nu),  mean_s | Sigma   ~ N(mu0, Sigma / kappa)
  diag       var_sj  ~ IG(alpha, beta_j), mean_sj | var_sj ~ N(mu0_j, var_sj / kappa)
  spherical  var_s   ~ IG(alpha, mean(beta)), mean_s | var_s ~ N(mu0, var_s I / kappa)
with nu = d + 1 + cov_strength, Psi = (nu + d + 1) cov_scale diag(var0) (prior mode cov_scale diag(var0)),
alpha = 1 + cov_strength / 2, beta = (alpha + 1) cov_scale var0. The MAP estimate is finite and positive
definite whatever the data (an empty state gets the prior mode).
Student-t degrees of freedom, where the spec fits them:  nu_s ~ Gamma(dof_shape, dof_rate), by default
Gamma(2, 0.1) (mode 10, mean 20; Juarez & Steel 2010's prior for a t's dof): weak, it decides nu only where a
configuration has few rows (none: its mode), where the likelihood alone is flat or runs to the bounds [0.5,
1000]. Its M-step is learning/densities.py's.
Mixtures (per configuration): weights ~ Dirichlet(1 + a) (a = pseudo_count), and each component's mean and
  covariance the Gaussian prior above, with the group's mu0 and var0; their M-step is learning/densities.py's.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist

from ..errors import QSRKError
from ..params import (
    Gaussian,
    Params,
    full_covariance,
    group_config_shape,
    initial_zero_masks,
    transition_zero_masks,
)
from ..spec import ModelSpec

DOF_PRIOR = (2.0, 0.1)  # (shape, rate) of the Gamma prior on fitted Student-t dof (module docstring)


def log_dof_prior(dof, shape: float, rate: float):
    """sum_s log Gamma(nu_s; shape, rate) of the degrees of freedom nu [...] (a JAX scalar)."""
    return jnp.sum(dist.Gamma(shape, rate).log_prob(jnp.asarray(dof)))


@dataclass(frozen=True)
class PriorOptions:
    """Strengths of the priors. pseudo_count a > 0 per CPT entry; mean_strength kappa > 0 (pseudo-samples of
    the prior mean); cov_strength > 0 (extra degrees of freedom); cov_scale: prior mode covariance as a
    fraction of the data's per-metric variance; dof_shape, dof_rate > 0: the Gamma prior of fitted Student-t
    degrees of freedom."""

    pseudo_count: float = 1.0
    mean_strength: float = 0.01
    cov_strength: float = 1.0
    cov_scale: float = 1e-3
    backoff_strength: float = 0.0  # b >= 0: pseudo-counts of a CPT row's back-off row (map_transitions)
    dof_shape: float = DOF_PRIOR[0]  # fitted Student-t dof ~ Gamma(dof_shape, dof_rate)
    dof_rate: float = DOF_PRIOR[1]

    def __post_init__(self):
        for name in ("pseudo_count", "mean_strength", "cov_strength", "cov_scale", "dof_shape", "dof_rate"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise QSRKError(f"prior.{name}: expected a finite number > 0, got {value!r}")
        if not np.isfinite(self.backoff_strength) or self.backoff_strength < 0:
            raise QSRKError(f"prior.backoff_strength: expected a finite number >= 0, got {self.backoff_strength!r}")


class GroupHyper(NamedTuple):
    """Data-driven hyperparameters of one observation group: prior mean mu0 [d] and scale var0 [d]."""

    mu0: np.ndarray
    var0: np.ndarray


def group_hyper_from_moments(count: np.ndarray, total: np.ndarray, total_sq: np.ndarray) -> GroupHyper:
    """Per-metric count, sum and sum of squares of the observed values -> GroupHyper (var0 floored)."""
    count = np.asarray(count, dtype=np.float64)
    n = np.maximum(count, 1.0)
    mu0 = np.asarray(total, dtype=np.float64) / n
    var0 = np.asarray(total_sq, dtype=np.float64) / n - mu0**2
    var0 = np.where(count > 1, np.maximum(var0, 1e-6), 1.0)
    return GroupHyper(np.where(count > 0, mu0, 0.0), var0)


def row_moments(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(count, sum, sum of squares) per column [d] over the observed values of rows x [N, d] (NaN = missing)."""
    x = np.asarray(x, dtype=np.float64)
    ok = ~np.isnan(x)
    x0 = np.where(ok, x, 0.0)
    return ok.sum(0).astype(np.float64), x0.sum(0), (x0**2).sum(0)


def metric_moments(spec: ModelSpec, metrics: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per group, (count, sum, sum of squares) per metric over observed values of metrics [B, T, M]."""
    cols = spec.metric_columns
    metrics = np.asarray(metrics, dtype=np.float64)
    return [row_moments(metrics[..., [cols.index(m) for m in group.metrics]].reshape(-1, len(group.metrics)))
            for group in spec.observations]


def check_moments(spec: ModelSpec, moments, source: str = "metrics") -> None:
    """Raise QSRKError for a metric column that is never observed (all NaN)."""
    for group, (count, _, _) in zip(spec.observations, moments, strict=True):
        for m, c in zip(group.metrics, count, strict=True):
            if c == 0:
                raise QSRKError(f"{source}: column {m!r} (observation group {group.name!r}) is all NaN; "
                                "expected at least one observed value to learn its Gaussian")


def hyper_for(spec: ModelSpec, moments) -> tuple[GroupHyper, ...]:
    return tuple(group_hyper_from_moments(*m) for m in moments)


def _dims(prior: PriorOptions, d: int):
    nu = d + 1.0 + prior.cov_strength
    alpha = 1.0 + prior.cov_strength / 2.0
    return nu, alpha


def psi_matrix(prior: PriorOptions, hyper: GroupHyper) -> np.ndarray:
    d = len(hyper.mu0)
    nu, _ = _dims(prior, d)
    return (nu + d + 1.0) * prior.cov_scale * (hyper.var0 * np.eye(d))  # diag(var0); traceable in hyper


def ig_beta(prior: PriorOptions, hyper: GroupHyper) -> np.ndarray:
    _, alpha = _dims(prior, len(hyper.mu0))
    return (alpha + 1.0) * prior.cov_scale * hyper.var0


# ---- MAP M-steps -------------------------------------------------------------------------------------------
def map_table(counts: np.ndarray, mask: np.ndarray | None, prior: PriorOptions) -> np.ndarray:
    """Dirichlet MAP of probability rows over the last axis: (N + a) mask / sum."""
    a = (np.asarray(counts, dtype=np.float64) + prior.pseudo_count)
    if mask is not None:
        a = a * mask
    return a / a.sum(-1, keepdims=True)


def map_initial(spec: ModelSpec, counts, prior: PriorOptions) -> tuple[np.ndarray, ...]:
    """Initial tables from expected counts (joint: one table over all variables; else one per variable); the
    states the state zeros forbid get exactly 0."""
    out = []
    for c, mask in zip(counts, initial_zero_masks(spec), strict=True):
        c = np.asarray(c, dtype=np.float64)
        out.append(map_table(c.reshape(-1), mask.reshape(-1), prior).reshape(c.shape))
    return tuple(out)


def map_transitions(spec: ModelSpec, counts, prior: PriorOptions) -> tuple[np.ndarray, ...]:
    """CPTs from (expected) counts [*parents, n_v] per variable: the one estimator of fit_supervised and EM.

    backoff_strength b = 0: the Dirichlet MAP (N + a) mask / sum. b > 0, for a variable that is its own parent
    and has others: T(. | own, rest) = (N(own, rest, .) + a + b B(. | own)) mask / sum, with the back-off row
    B(. | own) = map_table(N summed over the other parents), e.g. R' | R, Q shrunk toward R' | R, so a rarely
    seen row keeps its variable's stickiness instead of being flattened by the uniform pseudo-counts. (An
    empirical-Bayes prior: B follows the counts, so log_prior, which scores b = 0, is not what EM then climbs.)
    """
    out = []
    for v, (c, mask) in enumerate(zip(counts, transition_zero_masks(spec), strict=True)):
        c = np.asarray(c, dtype=np.float64)
        var = spec.variables[v]
        if prior.backoff_strength == 0 or var.name not in var.parents or len(var.parents) < 2:
            out.append(map_table(c, mask, prior))
            continue
        own = var.parents.index(var.name)
        rest = tuple(i for i in range(len(var.parents)) if i != own)
        backoff = map_table(c.sum(rest, keepdims=True), None if mask is None else mask.max(rest, keepdims=True),
                            prior)
        out.append(map_table(c + prior.backoff_strength * backoff, mask, prior))
    return tuple(out)


def map_gaussian(kind: str, n: np.ndarray, ex: np.ndarray, exx: np.ndarray, hyper: GroupHyper,
                 prior: PriorOptions, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conjugate MAP (joint mode) of one group's Gaussians from expected statistics in centred coordinates.

    n [S], ex [S, d] = sum_t gamma_s(t) E[x_t - c], exx [S, d, d] = sum_t gamma_s(t) E[(x_t - c)(x_t - c)^T].
    Returns (mean [S, d], cov in the kind's layout: full [S, d, d], diag [S, d], tied [d, d], spherical [S]).
    """
    d = ex.shape[-1]
    kappa = prior.mean_strength
    nu, alpha = _dims(prior, d)
    mu0 = hyper.mu0 - centre
    kn = kappa + n
    mun = (kappa * mu0[None] + ex) / kn[:, None]
    scatter = exx + kappa * np.outer(mu0, mu0)[None] - kn[:, None, None] * mun[:, :, None] * mun[:, None, :]
    scatter = 0.5 * (scatter + np.swapaxes(scatter, -1, -2))
    mean = mun + centre
    if kind == "full":
        cov = (psi_matrix(prior, hyper)[None] + scatter) / (nu + n + d + 2.0)[:, None, None]
    elif kind == "tied":
        s = len(n)
        cov = (psi_matrix(prior, hyper) + scatter.sum(0)) / (nu + n.sum() + s + d + 1.0)
    elif kind == "diag":
        diag = np.maximum(np.diagonal(scatter, axis1=-2, axis2=-1), 0.0)
        cov = (ig_beta(prior, hyper)[None] + 0.5 * diag) / (alpha + 0.5 * n + 1.5)[:, None]
    elif kind == "spherical":
        tr = np.maximum(np.trace(scatter, axis1=-2, axis2=-1), 0.0)
        cov = (ig_beta(prior, hyper).mean() + 0.5 * tr) / (alpha + 0.5 * n * d + 1.0 + 0.5 * d)
    else:
        raise QSRKError(f"covariance: expected one of full, diag, tied, spherical, got {kind!r}")
    return mean, cov


# ---- exact log prior density (numpyro) ---------------------------------------------------------------------
def _log_dirichlet_rows(table, mask, a: float):
    """sum over rows of log Dirichlet(row restricted to its allowed entries; concentration 1 + a)."""
    n = table.shape[-1]
    rows = jnp.reshape(table, (-1, n))
    m = np.ones((rows.shape[0], n), bool) if mask is None else np.asarray(mask).reshape(-1, n) > 0
    total = 0.0
    for pattern in np.unique(m, axis=0):
        sel = np.flatnonzero((m == pattern).all(-1))
        cols = np.flatnonzero(pattern)
        x = rows[sel][:, cols]
        if len(cols) == 1:
            continue  # a one-point support: density 1
        x = x / jnp.sum(x, -1, keepdims=True)
        # no support check: a float32 row renormalised over 27 entries can miss numpyro's simplex tolerance by
        # rounding alone, which read as -inf (and stopped EM) although every entry is positive
        total = total + jnp.sum(dist.Dirichlet(jnp.full(x.shape, 1.0 + a), validate_args=False).log_prob(x))
    return total


def _log_inverse_wishart(cov, psi, nu):
    """log IW(cov; psi, nu) via numpyro's Wishart of the precision: IW density = W(cov^-1; nu, rate=psi)
    |cov|^-(d+1)."""
    d = cov.shape[-1]
    prec = jnp.linalg.inv(cov)
    prec = 0.5 * (prec + jnp.swapaxes(prec, -1, -2))
    logdet = jnp.linalg.slogdet(cov)[1]
    with warnings.catch_warnings():  # a collapsed cov gives -inf, which the fits report as the error
        warnings.filterwarnings("ignore", message="Out-of-support values", category=UserWarning)
        return dist.Wishart(nu, rate_matrix=jnp.asarray(psi)).log_prob(prec) - (d + 1) * logdet


def log_gaussian_prior(covariance: str, mean, cov, component_shape: tuple, hyper: GroupHyper, prior: PriorOptions):
    """sum over components (a Gaussian group's configurations, or a mixture's configurations x components,
    `component_shape`) of the Gaussian prior above: mean [*component_shape, d], cov of the `covariance` kind
    (tied: one [d, d] for all). A JAX scalar, differentiable in mean and cov, traceable in hyper."""
    d = jnp.shape(mean)[-1]
    nu, alpha = _dims(prior, d)
    kappa = prior.mean_strength
    mean = jnp.reshape(jnp.asarray(mean), (-1, d))
    mu0 = jnp.asarray(hyper.mu0)
    cov = jnp.asarray(cov)
    if covariance in ("full", "tied"):
        covs = jnp.reshape(full_covariance(covariance, cov, tuple(component_shape), d), (-1, d, d))
        psi = psi_matrix(prior, hyper)
        total = jnp.sum(_log_inverse_wishart(cov.reshape(-1, d, d) if covariance == "full" else cov, psi, nu))
        return total + jnp.sum(dist.MultivariateNormal(mu0, covs / kappa).log_prob(mean))
    var = jnp.reshape(cov, (-1, d) if covariance == "diag" else (-1, 1))
    beta = ig_beta(prior, hyper)
    beta = beta if covariance == "diag" else beta.mean()[None]
    total = jnp.sum(dist.InverseGamma(alpha, jnp.asarray(beta)).log_prob(var))
    return total + jnp.sum(dist.Normal(mu0, jnp.sqrt(jnp.broadcast_to(var, mean.shape) / kappa)).log_prob(mean))


def group_log_prior(group, gp, hyper: GroupHyper, prior: PriorOptions):
    """log p(theta_g) of one observation group's parameters gp (any configuration shape: the spec's, or one
    configuration's, as the separable M-step scores them): Gaussian: the conjugate prior above; Student-t:
    the Gamma prior of fitted dof; mixture: Dirichlet(1 + a) on each configuration's weights and the Gaussian
    prior on each component (it keeps a component the data leave empty at the data's centre and spread,
    instead of flat in its mean: such a component drifted to 3.7e6 standard deviations out, where float32
    densities are noise, and won every row); threshold: none (its floors only)."""
    if group.kind == "student_t":
        return log_dof_prior(gp.dof, prior.dof_shape, prior.dof_rate) if group.dof is None else 0.0
    if group.kind == "mixture":
        weights = jnp.asarray(gp.weights)
        return (_log_dirichlet_rows(weights, None, prior.pseudo_count)
                + log_gaussian_prior(group.covariance, gp.mean, gp.cov, weights.shape, hyper, prior))
    if group.kind == "gaussian":
        return log_gaussian_prior(group.covariance, gp.mean, gp.cov, jnp.shape(gp.mean)[:-1], hyper, prior)
    return 0.0


def log_prior(spec: ModelSpec, params: Params, hyper: tuple[GroupHyper, ...], prior: PriorOptions):
    """log p(theta) under the priors above (a JAX scalar; differentiable in params, traceable in hyper)."""
    a = prior.pseudo_count
    total = 0.0
    for p, m in zip(params.initial, initial_zero_masks(spec), strict=True):
        total = total + _log_dirichlet_rows(jnp.reshape(jnp.asarray(p), (1, -1)), m.reshape(1, -1), a)
    for t, m in zip(params.transitions, transition_zero_masks(spec), strict=True):
        total = total + _log_dirichlet_rows(jnp.asarray(t), m, a)
    for g, (group, gp) in enumerate(zip(spec.observations, params.observations, strict=True)):
        total = total + group_log_prior(group, gp, hyper[g], prior)
    return total


def as_params(spec: ModelSpec, initial, transitions, observations) -> Params:
    """float32 Params from float64 pieces: observations per group a (mean, cov) pair (a Gaussian) or a
    group's parameters of another kind, kept as they are."""
    f32 = np.float32

    def group(g, gp):
        if spec.observations[g].kind != "gaussian":
            return gp
        m, c = gp
        return Gaussian(np.asarray(m, f32).reshape(group_config_shape(spec, g) + (m.shape[-1],)), np.asarray(c, f32))

    return Params(tuple(np.asarray(x, f32) for x in initial), tuple(np.asarray(x, f32) for x in transitions),
                  tuple(group(g, gp) for g, gp in enumerate(observations)))
