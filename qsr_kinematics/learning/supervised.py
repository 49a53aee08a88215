"""Supervised fitting from labelled sequences: Dirichlet-smoothed counts and shrunk Gaussian moments.

CPT row:  T_v(. | pa) = (N(pa, .) + a) / (N(pa) + a n_v) from steps where the child and its parents are labelled
(priors.map_transitions, shared with EM's M-step; optionally shrunk toward a back-off row, e.g. R' | R).
Gaussian for configuration s of a group, from its complete rows (all group metrics observed):
  mean_s = (n_s xbar_s + k mu0_s) / (n_s + k),   cov_s = (S_s + k_c Sigma_w) / (n_s + k_c) + floor I
where mu0_s is the additive back-off (global mean plus one main effect per given variable, fitted by least
squares) and Sigma_w the pooled within-configuration covariance, so configurations with few or no samples get
sensible values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import QSRKError
from ..params import (
    Gaussian,
    Params,
    group_config_shape,
    initial_shapes,
    transition_shape,
)
from ..spec import ModelSpec
from .densities import fit_group, floors_for, initial_group, non_conjugate
from .priors import DOF_PRIOR, PriorOptions, map_initial, map_transitions


@dataclass(frozen=True)
class SupervisedOptions:
    pseudo_count: float = 1.0       # Dirichlet pseudo-count a per CPT entry
    backoff_strength: float = 0.0   # b: pseudo-counts of the back-off row (priors.map_transitions)
    mean_strength: float = 1.0      # k: pseudo-samples of the back-off mean
    cov_strength: float | None = None  # k_c, default d + 2 pseudo-samples of the pooled covariance
    covariance_floor: float = 1e-4  # added to every variance, in the metrics' units squared (fit passes
    #                                 standardised metrics: a fraction of each column's squared robust scale)
    dof_shape: float = DOF_PRIOR[0]  # fitted Student-t dof ~ Gamma(dof_shape, dof_rate), as PriorOptions'
    dof_rate: float = DOF_PRIOR[1]

    def __post_init__(self):
        # 0 is allowed (the plain maximum-likelihood moments); a configuration it leaves undefined is refused by
        # name in fit_supervised. pseudo_count, backoff_strength and the dof prior are checked by PriorOptions.
        for name in ("mean_strength", "cov_strength", "covariance_floor"):
            value = getattr(self, name)
            if value is None and name == "cov_strength":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not np.isfinite(value) \
                    or value < 0:
                raise QSRKError(f"supervised.{name}: expected a finite number >= 0, got {value!r}")


def _labels_for(spec: ModelSpec, labels: np.ndarray) -> np.ndarray:
    if labels.shape[-1] != len(spec.variables):
        raise QSRKError(f"labels: expected one label column per variable ({len(spec.variables)}: "
                        f"{[v.label_column for v in spec.variables]}), got {labels.shape[-1]}")
    return labels


def _count_joint_initial(counts: np.ndarray, first: np.ndarray) -> None:
    """Add each sequence's first labels [B, V] (-1 = unlabelled) to the joint initial counts [n_1, ..., n_V].

    A first step with some variables unlabelled counts 1 spread evenly over their labels (weight 1 / prod n_u on
    each completion), so its labelled part's joint is counted as it is. Real tables need it: QTC is a rate,
    undefined at a recording's first frame, and requiring every label there left the initial at its prior."""
    missing = first < 0
    for pattern in np.unique(missing, axis=0):
        if pattern.all():
            continue  # nothing labelled: no evidence about the first step
        rows = (missing == pattern).all(-1)
        index = tuple(slice(None) if m else first[rows, v] for v, m in enumerate(pattern))
        weight = 1.0 / np.prod([counts.shape[v] for v in np.flatnonzero(pattern)])
        np.add.at(counts, index, weight)


def count_statistics(spec: ModelSpec, labels: np.ndarray, lengths: np.ndarray):
    """Counts (initial, per-variable transition) from labels [B, T, V] (-1 = unlabelled)."""
    labels = _labels_for(spec, np.asarray(labels))
    b, t_len, nvar = labels.shape
    valid = np.arange(t_len)[None, :] < np.asarray(lengths)[:, None]
    lab = np.where(valid[..., None], labels, -1)
    first = lab[:, 0]
    init_counts = []
    for shape in initial_shapes(spec):
        c = np.zeros(shape)
        if spec.initial == "joint":
            _count_joint_initial(c, first)
        else:
            v = len(init_counts)
            ok = first[:, v] >= 0
            np.add.at(c, first[ok, v], 1.0)
        init_counts.append(c)
    trans_counts = []
    prev, nxt = lab[:, :-1].reshape(-1, nvar), lab[:, 1:].reshape(-1, nvar)
    for v, var in enumerate(spec.variables):
        parents = [spec.index(p) for p in var.parents]
        c = np.zeros(transition_shape(spec, v))
        ok = (nxt[:, v] >= 0) & (prev[:, parents] >= 0).all(-1) if parents else nxt[:, v] >= 0
        np.add.at(c, tuple(prev[ok][:, u] for u in parents) + (nxt[ok, v],), 1.0)
        trans_counts.append(c)
    return init_counts, trans_counts


def fit_supervised(spec: ModelSpec, labels: np.ndarray, metrics: np.ndarray, lengths: np.ndarray,
                   options: SupervisedOptions | None = None, as_start: bool = False):
    """Fit a spec to labelled data. labels [B, T, V] int (-1 unlabelled), metrics [B, T, M] (spec columns).
    as_start: the start of a fit (EM, gradient, Bayes) on these data: the non-conjugate groups' solvers pad
    their rows as EM's M-steps pad all of a group's observed rows, so that the start and the M-steps share
    one compilation (a 10-iteration EM fit of tests/specs.KIND_SPECS[0] from its two starts, 10 % labels:
    9 solver compilations, 76.9 s; 4 with it, 55.3 s).

    Returns (Params, info) where info holds the sample counts per CPT and group.
    """
    opt = options or SupervisedOptions()
    labels = _labels_for(spec, np.asarray(labels))
    metrics = np.asarray(metrics, dtype=np.float64)
    lengths = np.asarray(lengths)
    if metrics.shape[:2] != labels.shape[:2] or metrics.shape[-1] != len(spec.metric_columns):
        raise QSRKError(f"metrics: expected shape {list(labels.shape[:2]) + [len(spec.metric_columns)]}, "
                        f"got {list(metrics.shape)}")
    init_counts, trans_counts = count_statistics(spec, labels, lengths)
    if sum(c.sum() for c in trans_counts) == 0:
        raise QSRKError("fit: no labelled transitions (need sequences of at least 2 labelled steps)")
    # the CPT estimator EM's M-step uses too, so fully labelled EM is exactly this counting; the dof prior is
    # for the non-conjugate groups below
    prior = PriorOptions(pseudo_count=opt.pseudo_count, backoff_strength=opt.backoff_strength,
                         dof_shape=opt.dof_shape, dof_rate=opt.dof_rate)
    initial = tuple(t.astype(np.float32) for t in map_initial(spec, init_counts, prior))
    transitions = [t.astype(np.float32) for t in map_transitions(spec, trans_counts, prior)]
    t_len = labels.shape[1]
    valid = np.arange(t_len)[None, :] < lengths[:, None]
    cols = spec.metric_columns
    observations, group_counts = [], []
    for g, group in enumerate(spec.observations):
        given = [spec.index(x) for x in group.given]
        x = metrics[..., [cols.index(m) for m in group.metrics]]
        lab = labels[..., given]
        ok = valid & ~np.isnan(x).any(-1) & (lab >= 0).all(-1)
        xs, ls = x[ok], lab[ok]
        if len(xs) < 2:
            with_metrics = int((valid & ~np.isnan(x).any(-1)).sum())
            with_labels = int((valid & (lab >= 0).all(-1)).sum())
            columns = [spec.variable(v).label_column for v in group.given]
            raise QSRKError(f"fit: observation group {group.name!r} has {len(xs)} complete labelled rows (all of "
                            f"metrics {list(group.metrics)} observed and labels {columns} of {list(group.given)} "
                            f"present); expected at least 2 (rows with all its metrics: {with_metrics}, with all "
                            f"those labels: {with_labels})")
        gp, n = _gaussian_moments(spec, g, xs, ls, opt)
        if non_conjugate(group):  # Student-t, mixture, threshold: weighted ML from the moments' Gaussian
            observed = int((valid & ~np.isnan(x).all(-1)).sum()) if as_start else 0  # EM's rows of the group
            gp = _fit_non_conjugate(spec, g, gp, x, lab, valid & (lab >= 0).all(-1), prior, observed)
        observations.append(gp)
        group_counts.append(n)
    info = {"initial_counts": init_counts, "transition_counts": trans_counts, "group_counts": group_counts}
    return Params(initial, tuple(transitions), tuple(observations)), info


def _fit_non_conjugate(spec: ModelSpec, g: int, gaussian: Gaussian, x: np.ndarray, lab: np.ndarray,
                       labelled: np.ndarray, prior: PriorOptions, min_rows: int = 0):
    """Group g of a non-Gaussian kind fitted to its labelled rows (any missingness): one-hot weights over the
    configurations, densities.initial_group then densities.fit_group under `prior` (the options' pseudo-count
    and dof prior; the mixture components' Gaussian prior at PriorOptions' defaults, with mu0 and var0 of
    these rows)."""
    cfg_shape = group_config_shape(spec, g)
    rows = labelled & ~np.isnan(x).all(-1)
    xs, ls = x[rows], lab[rows]
    flat = np.ravel_multi_index(tuple(ls.T), cfg_shape) if cfg_shape else np.zeros(len(xs), dtype=int)
    weights = np.zeros((len(xs), int(np.prod(cfg_shape))), np.float32)
    weights[np.arange(len(xs)), flat] = 1.0
    floors = floors_for(xs)
    start = initial_group(spec, g, gaussian, xs, weights, floors)
    fitted, _ = fit_group(spec, g, start, xs, weights, floors, prior=prior, min_rows=min_rows)
    return fitted


def _gaussian_moments(spec: ModelSpec, g: int, xs: np.ndarray, ls: np.ndarray, opt: SupervisedOptions):
    group = spec.observations[g]
    cfg_shape = group_config_shape(spec, g)
    d = xs.shape[1]
    n_cfg = int(np.prod(cfg_shape))
    flat = np.ravel_multi_index(tuple(ls.T), cfg_shape) if cfg_shape else np.zeros(len(xs), dtype=int)
    n = np.bincount(flat, minlength=n_cfg).astype(float)
    sums = np.zeros((n_cfg, d))
    np.add.at(sums, flat, xs)
    mu0 = xs.mean(0)
    backoff = _additive_backoff(xs, ls, cfg_shape, mu0).reshape(n_cfg, d)
    xbar = np.where(n[:, None] > 0, sums / np.maximum(n, 1)[:, None], backoff)
    k = opt.mean_strength
    kc = opt.cov_strength if opt.cov_strength is not None else d + 2.0
    singular = kc == 0 and opt.covariance_floor == 0 and group.covariance != "tied"  # tied: the pooled one
    few = np.flatnonzero(n < (2 if singular else 1 if k == 0 else 0))
    if len(few) and group.kind != "threshold":  # (a threshold's start does not use these moments)
        # no shrinkage to fall back on: the moments of that configuration are undefined (or singular)
        idx = np.unravel_index(few[0], cfg_shape) if cfg_shape else ()
        cond = ", ".join(f"{x}={spec.variable(x).labels[i]}" for x, i in zip(group.given, idx, strict=True))
        raise QSRKError(f"fit: observation group {group.name!r}: configuration ({cond or '-'}) has {int(n[few[0]])} "
                        f"complete labelled rows ({len(few)} configuration(s) have too few) and mean_strength "
                        f"{k:g}, cov_strength {kc:g}, covariance_floor {opt.covariance_floor:g} give it no "
                        "back-off; expected mean_strength > 0 (and cov_strength > 0 or covariance_floor > 0), or "
                        "at least 2 labelled rows of every configuration")
    mean = (n[:, None] * xbar + k * backoff) / (n[:, None] + k)
    resid = xs - xbar[flat]
    scatter = np.zeros((n_cfg, d, d))
    np.add.at(scatter, flat, resid[:, :, None] * resid[:, None, :])
    pooled = scatter.sum(0) / max(len(xs) - np.count_nonzero(n), 1)
    pooled = pooled + opt.covariance_floor * np.eye(d)
    cov = (scatter + kc * pooled) / (n + kc)[:, None, None] + opt.covariance_floor * np.eye(d)
    kind = group.covariance
    if kind == "tied":
        cov_out = pooled + opt.covariance_floor * np.eye(d)
    elif kind == "diag":
        cov_out = np.diagonal(cov, axis1=-2, axis2=-1).reshape(cfg_shape + (d,))
    elif kind == "spherical":
        cov_out = np.mean(np.diagonal(cov, axis1=-2, axis2=-1), -1).reshape(cfg_shape)
    else:
        cov_out = cov.reshape(cfg_shape + (d, d))
    return Gaussian(mean.reshape(cfg_shape + (d,)).astype(np.float32), np.asarray(cov_out, np.float32)), \
        n.reshape(cfg_shape)


def _additive_backoff(xs: np.ndarray, ls: np.ndarray, cfg_shape: tuple[int, ...], mu0: np.ndarray,
                      sweeps: int = 20) -> np.ndarray:
    """The additive model mu0 + sum_i e_i[s_i] (one main effect per given variable) fitted to rows xs [N, d]
    with configurations ls [N, n_given] by least squares (backfitting), as means [*cfg_shape, d].

    Each effect is fitted to the residual of the others, so it is not confounded by how the given variables
    co-occur (e.g. contact relations seen mostly at short distances); an unseen label has effect 0.
    """
    d = xs.shape[1]
    effects = [np.zeros((size, d)) for size in cfg_shape]
    counts = [np.bincount(ls[:, i], minlength=size)[:, None] for i, size in enumerate(cfg_shape)]
    resid = xs - mu0
    for _ in range(sweeps if len(cfg_shape) > 1 else 1):
        for i, size in enumerate(cfg_shape):
            partial = resid + effects[i][ls[:, i]]
            sums = np.zeros((size, d))
            np.add.at(sums, ls[:, i], partial)
            new = np.where(counts[i] > 0, sums / np.maximum(counts[i], 1), 0.0)
            resid = partial - new[ls[:, i]]
            effects[i] = new
    out = np.broadcast_to(mu0, cfg_shape + (d,)).copy()
    for i, e in enumerate(effects):
        shape = [1] * len(cfg_shape) + [d]
        shape[i] = len(e)
        out = out + e.reshape(shape)
    return out
