"""Random but sensible parameters for a spec, and ancestral sampling of labelled metric sequences."""

from __future__ import annotations

import numpy as np

from .calculi import QDC_BOUNDARIES, QTC_SYMBOLS
from .errors import QSRKError
from .params import (
    Gaussian,
    Params,
    full_covariance,
    group_config_shape,
    initial_shapes,
    state_zero_mask,
    transition_shape,
    transition_zero_masks,
)
from .spec import ModelSpec

RATE = 0.3  # m/s: typical speed of an approaching / receding symbol in the semantic means
METRIC_STD = {"m1": 0.05, "m2": 0.12, "m3": 0.1, "m4": 0.1, "m5": 0.1}


def _calculus(spec: ModelSpec, v: int) -> str | None:
    col = spec.variables[v].label_column
    return col if col in ("rcc", "qtc", "qdc") else None


def _qtc_symbols(label: str) -> tuple[str, str, str] | None:
    parts = label.split(",")
    if len(parts) == 3 and all(p in QTC_SYMBOLS for p in parts):
        return tuple(parts)
    if label in QTC_SYMBOLS:  # one-symbol QTC: the distance symbol
        return ("0", "0", label)
    return None


def _semantic_mean(spec: ModelSpec, group_metrics, given, config, rng) -> np.ndarray:
    """A plausible mean of the group's metrics for one configuration of its given variables."""
    labels = {_calculus(spec, v): spec.variables[v].labels[i] for v, i in zip(given, config, strict=True)}
    qdc_labels = next((spec.variables[v].labels for v in given if _calculus(spec, v) == "qdc"), None)
    if "qdc" in labels and qdc_labels is not None:
        edges = np.concatenate([[0.0], QDC_BOUNDARIES[: len(qdc_labels) - 1]])
        i = qdc_labels.index(labels["qdc"])
        width = 0.5 if i + 1 >= len(edges) else edges[min(i + 1, len(edges) - 1)] - edges[i]
        centre = edges[i] + 0.5 * width if i + 1 < len(edges) else edges[-1] + 0.3
    else:
        centre = 1.2
    rcc = labels.get("rcc")
    if rcc is None:
        m1 = max(centre - 0.3, 0.0)
    elif rcc == "DC":
        m1 = max(centre - 0.3, 0.08)
    else:
        m1 = 0.0
    m2 = centre  # m1 cannot tell PO, PP, PPi and EQ apart; only the dynamics can
    sym = _qtc_symbols(labels["qtc"]) if "qtc" in labels else None
    rate = {"-": -RATE, "0": 0.0, "+": RATE}
    q1, q2, q3 = sym if sym else ("0", "0", "0")
    values = {"m1": m1, "m2": m2, "m3": rate[q3], "m4": rate[q2], "m5": rate[q1]}
    out = []
    for m in group_metrics:
        base = values.get(m, rng.normal())
        out.append(base + rng.normal(0.0, 0.3 * METRIC_STD.get(m, 0.3)))
    return np.array(out)


def _transition_prior(spec: ModelSpec, v: int, parent_config: tuple[int, ...]) -> np.ndarray:
    """Dirichlet concentration of one CPT row: sticky, with kinematic drift from a QTC parent."""
    var = spec.variables[v]
    n = len(var.labels)
    alpha = np.full(n, 0.3)
    parents = [spec.index(p) for p in var.parents]
    cfg = dict(zip(parents, parent_config, strict=True))
    own = cfg.get(v)
    if own is not None:
        alpha[own] += 20.0
    qtc_parent = next((u for u in parents if _calculus(spec, u) == "qtc"), None)
    sym = _qtc_symbols(spec.variables[qtc_parent].labels[cfg[qtc_parent]]) if qtc_parent is not None else None
    kind = _calculus(spec, v)
    if own is not None and sym is not None:
        q3 = sym[2]
        if kind == "qdc":  # distance follows the sign of its rate (kinematics: x' = x + dt v)
            step = {"-": -1, "0": 0, "+": 1}[q3]
            alpha[int(np.clip(own + step, 0, n - 1))] += 6.0 if step else 0.0
        elif kind == "rcc" and "DC" in var.labels and "PO" in var.labels:
            dc, po = var.labels.index("DC"), var.labels.index("PO")
            if own == dc and q3 == "-":
                alpha[po] += 5.0
            if own == po and q3 == "+":
                alpha[dc] += 5.0
    return alpha


def random_params(spec: ModelSpec, seed: int = 0) -> Params:
    """A random model that behaves like the calculi it names (rcc/qtc/qdc label columns); any spec works."""
    rng = np.random.default_rng(seed)
    initial = tuple(rng.dirichlet(np.ones(int(np.prod(s)))).reshape(s).astype(np.float32)
                    for s in initial_shapes(spec))
    zero_masks = transition_zero_masks(spec)
    transitions = []
    for v in range(len(spec.variables)):
        shape = transition_shape(spec, v)
        table = np.empty(shape)
        for cfg in np.ndindex(*shape[:-1]):
            row = rng.dirichlet(_transition_prior(spec, v, cfg)) * zero_masks[v][cfg]
            table[cfg] = row / row.sum()
        transitions.append(table.astype(np.float32))
    observations = []
    for g, group in enumerate(spec.observations):
        cfg_shape = group_config_shape(spec, g)
        given = tuple(spec.index(x) for x in group.given)
        d = len(group.metrics)
        mean = np.empty(cfg_shape + (d,))
        for cfg in np.ndindex(*cfg_shape):
            mean[cfg] = _semantic_mean(spec, group.metrics, given, cfg, rng)
        std = np.array([METRIC_STD.get(m, 0.3) for m in group.metrics])
        n_cfg = int(np.prod(cfg_shape))

        def random_cov(std=std, d=d):
            a = rng.normal(size=(d, d)) * 0.3
            corr = a @ a.T + np.eye(d)
            dinv = 1 / np.sqrt(np.diag(corr))
            corr = corr * dinv[:, None] * dinv[None, :]
            s = std * rng.uniform(0.7, 1.3, size=d)
            return corr * s[:, None] * s[None, :]

        if group.covariance == "tied":
            cov = random_cov()
        else:
            full = np.stack([random_cov() for _ in range(n_cfg)]).reshape(cfg_shape + (d, d))
            cov = {"full": full, "diag": np.diagonal(full, axis1=-2, axis2=-1),
                   "spherical": np.mean(np.diagonal(full, axis1=-2, axis2=-1), axis=-1)}[group.covariance]
        observations.append(Gaussian(mean.astype(np.float32), np.asarray(cov, dtype=np.float32)))
    return Params(initial, tuple(transitions), tuple(observations))


def _categorical(rng, probs: np.ndarray) -> np.ndarray:
    """One draw per row of probs [N, n]."""
    c = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[0]) * c[:, -1]
    return np.minimum((u[:, None] > c).sum(-1), probs.shape[-1] - 1)


def sample(spec: ModelSpec, params: Params, num_sequences: int, num_steps: int, seed: int = 0,
           max_rejections: int = 100):
    """Draw labelled sequences: (labels [B, T, V] int32, metrics [B, T, M] float32, columns M).

    Ancestral sampling: z_1 ~ initial, z_t ~ prod_v T_v, m_t | z_t from the groups' Gaussians. Joint states
    declared impossible (state_zeros) are redrawn, i.e. each step samples the renormalised allowed chain.
    Every metric must belong to one group only (a product of groups over one metric is not generative).
    """
    if num_sequences < 1 or num_steps < 1:
        raise QSRKError(f"sample: expected sequences >= 1 and steps >= 1, got {num_sequences}, {num_steps}")
    seen: dict[str, str] = {}
    for g in spec.observations:
        for m in g.metrics:
            if m in seen:
                raise QSRKError(f"sample: metric {m!r} is observed by groups {seen[m]!r} and {g.name!r}; a spec "
                                "that scores one metric twice (e.g. the independent-HMM comparison) is not a "
                                "generative model of the metrics; sample from a spec such as qsrnet")
            seen[m] = g.name
    rng = np.random.default_rng(seed)
    nvar, b = len(spec.variables), num_sequences
    sizes = spec.sizes
    allowed = state_zero_mask(spec).astype(bool) if spec.state_zeros else None
    parents = [[spec.index(p) for p in var.parents] for var in spec.variables]
    tables = [np.asarray(t, dtype=np.float64) for t in params.transitions]
    init = [np.asarray(p, dtype=np.float64) for p in params.initial]
    labels = np.zeros((b, num_steps, nvar), dtype=np.int32)

    def draw_initial(n):
        if spec.initial == "joint":
            flat = init[0].reshape(-1)
            idx = _categorical(rng, np.broadcast_to(flat, (n, flat.size)))
            return np.stack(np.unravel_index(idx, sizes), axis=-1)
        return np.stack([_categorical(rng, np.broadcast_to(p, (n, p.size))) for p in init], axis=-1)

    def draw_next(prev):
        nxt = np.empty_like(prev)
        for v in range(nvar):
            rows = tables[v][tuple(prev[:, u] for u in parents[v])] if parents[v] else \
                np.broadcast_to(tables[v], (prev.shape[0], sizes[v]))
            nxt[:, v] = _categorical(rng, rows)
        return nxt

    def with_rejection(draw, arg):
        z = draw(arg)
        if allowed is None:
            return z
        for _ in range(max_rejections):
            bad = ~allowed[tuple(z.T)]
            if not bad.any():
                return z
            z[bad] = draw(arg[bad] if isinstance(arg, np.ndarray) else int(bad.sum()))
        raise QSRKError("sample: could not draw an allowed joint state (state_zeros too restrictive)")

    labels[:, 0] = with_rejection(draw_initial, b)
    for t in range(1, num_steps):
        labels[:, t] = with_rejection(draw_next, labels[:, t - 1])
    columns = spec.metric_columns
    metrics = np.zeros((b, num_steps, len(columns)), dtype=np.float32)
    for g, group in enumerate(spec.observations):
        given = [spec.index(x) for x in group.given]
        d = len(group.metrics)
        cfg = tuple(labels[..., v] for v in given)
        mean = np.asarray(params.observations[g].mean, dtype=np.float64)[cfg]
        cov = np.asarray(full_covariance(group.covariance, np.asarray(params.observations[g].cov),
                                         group_config_shape(spec, g), d), dtype=np.float64)
        chol = np.linalg.cholesky(cov)[cfg] if cov.ndim > 2 else np.linalg.cholesky(cov)
        noise = rng.normal(size=(b, num_steps, d))
        x = mean + np.einsum("...ij,...j->...i", chol, noise)
        for i, m in enumerate(group.metrics):
            metrics[..., columns.index(m)] = x[..., i]
    return labels, metrics, columns
