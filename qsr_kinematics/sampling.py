"""Random but sensible parameters for a spec, and ancestral sampling of labelled metric sequences.

The parameters follow the calculi a spec names (label columns rcc, qtc, qdc), so that every relation has the
metric signature it has in real RGB-D data and a model sampled here is identifiable from m1..m5 alone:

* QDC: the centre distance m2 lies in the relation's band of QDC_BOUNDARIES (very_close [0, 0.5) m, ...).
* RCC-5, with s = CONTACT_SIZE (0.3 m, a typical sum of the two objects' half extents in a kitchen):
  DC:  m1 = the gap (>= 0.1 m) and m2 = gap + s;
  PO:  m1 = 0 and m2 ~ 0.8 s (overlapping objects: a little under the sum of their sizes);
  PP, PPi: m1 = 0 and m2 ~ 0.3 s (one centre inside the other object, small against the container);
  EQ:  m1 = 0 and m2 ~ 0 (only the centroid noise).
  Touching objects have m1 = 0 up to sensor noise, so m1's spread in contact is 5 mm (the point spacing), not
  DC's 5 cm; m2's spread in contact is set by the objects' sizes (a few cm), not by the 0.5 m wide band.
  PP and PPi are mirror images (swap the pair and one becomes the other), so no size or distance can tell them
  apart; what can is who moves: the contained object is the one being handled (a spoon in a pot, a cup in the
  sink) and the container the one that rarely moves, so in PP (the subject inside the object) the subject's
  rate m5 has 1.3 x the typical speed and the object's rate m4 0.7 x, and in PPi the converse.
  A contact relation with D beyond very_close needs large objects (PO) or is impossible (EQ), but the DBN
  cannot forbid it (R and D move independently given Q); the dynamics below keep it rare (about 0.5 % of
  the steps are EQ, PP or PPi beyond very_close), and there m2 keeps the same offsets above the band's lower edge.
* QTC: each rate (q1 <- m5, q2 <- m4, q3 <- m3) has mean -RATE, 0 or +RATE for "-", "0", "+" and spread 0.08
  m/s; since m3 ~ m4 + m5 to first order, triples whose q3 contradicts q1, q2 (e.g. "+,+,-") are rarely
  entered or started in (13 of the 27 are consistent).
* Dynamics: sticky rows, and R and D change by motion, hardly by jumps: D follows the sign of q3 (x' = x + dt v);
  R: DC -> PO when approaching (q3 "-"; rare per step, as touching needs the objects close), PO -> DC when
  receding (fast: contact ends as soon as the objects part), PO -> PP when the subject moves in (q1 "-") and
  -> PPi when the object does (q2 "-"), the other one still, PP / PPi -> PO when receding, PP / PPi -> EQ when
  approaching and EQ -> PO when receding (weights RCC_MOVE_WEIGHTS).
* Initial: a random joint table that rarely starts a contact relation beyond very_close.
"""

from __future__ import annotations

import numpy as np

from .calculi import QDC_BOUNDARIES, QTC_SYMBOLS
from .errors import QSRKError
from .params import (
    Gaussian,
    Mixture,
    Params,
    StudentT,
    Threshold,
    full_covariance,
    group_config_shape,
    initial_shapes,
    initial_zero_masks,
    state_zero_mask,
    transition_shape,
    transition_zero_masks,
    validate_params,
)
from .spec import ModelSpec

RATE = 0.3  # m/s: typical speed of an approaching / receding symbol in the semantic means
METRIC_STD = {"m1": 0.05, "m2": 0.12, "m3": 0.08, "m4": 0.08, "m5": 0.08}
CONTACT_SIZE = 0.3  # m: s, a typical sum of the two objects' half extents
MIN_GAP = 0.1       # m: the smallest typical gap m1 of disconnected objects
RCC_MOVE_WEIGHTS = {"touch": 0.2, "enter": 3.0, "match": 1.0, "release": 40.0, "leave": 30.0}
# RCC-5 contact relations: (m2 offset in units of s, m2 spread in m, m1 spread in m, (m5, m4) speed factors)
CONTACT_SIGNATURE = {
    "PO": (0.8, 0.05, 0.005, (1.0, 1.0)),
    "PP": (0.3, 0.04, 0.005, (1.3, 0.7)),
    "PPi": (0.3, 0.04, 0.005, (0.7, 1.3)),
    "EQ": (0.0, 0.02, 0.005, (1.0, 1.0)),
}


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


def _qtc_consistent(labels: tuple[str, ...]) -> np.ndarray:
    """[n] bool: QTC triples whose q3 can follow from q1, q2 (m3 ~ m4 + m5 to first order: "+,+" recede, "-,0"
    approach, only "+,-" / "-,+" leave q3 free); labels that are not triples count as consistent."""
    sign = {"-": -1, "0": 0, "+": 1}
    out = []
    for label in labels:
        sym = label.split(",")
        if len(sym) != 3 or not all(x in sign for x in sym):
            out.append(True)
            continue
        a, b, c = (sign[x] for x in sym)
        out.append(a * b < 0 or c == int(np.sign(a + b)))
    return np.array(out)


def _qdc_band(labels: tuple[str, ...], label: str) -> tuple[float, float]:
    """(lower edge, centre) in metres of a QDC relation's band of m2 (the last band is open: 0.3 m past)."""
    edges = np.concatenate([[0.0], QDC_BOUNDARIES[: len(labels) - 1]])
    i = labels.index(label)
    if i + 1 < len(edges):
        return float(edges[i]), float(0.5 * (edges[i] + edges[i + 1]))
    return float(edges[i]), float(edges[i] + 0.3)


def _semantic_signature(spec: ModelSpec, group_metrics, given, config, rng) -> tuple[np.ndarray, np.ndarray]:
    """(mean [d], spread [d]) of the group's metrics for one configuration of its given variables (module
    docstring: the signature of each relation)."""
    labels = {_calculus(spec, v): spec.variables[v].labels[i] for v, i in zip(given, config, strict=True)}
    qdc_labels = next((spec.variables[v].labels for v in given if _calculus(spec, v) == "qdc"), None)
    if "qdc" in labels and qdc_labels is not None:
        low, centre = _qdc_band(qdc_labels, labels["qdc"])
    else:
        low, centre = 0.0, 1.2
    spread = dict(METRIC_STD)
    speed = (1.0, 1.0)  # (subject m5, object m4)
    rcc = labels.get("rcc")
    if rcc in CONTACT_SIGNATURE:
        level, spread["m2"], spread["m1"], speed = CONTACT_SIGNATURE[rcc]
        m1, m2 = 0.0, low + level * CONTACT_SIZE
    else:  # DC or no RCC variable: a gap, and the centres at least s further apart
        m1 = max(centre - CONTACT_SIZE, MIN_GAP)
        m2 = max(centre, m1 + CONTACT_SIZE)
    sym = _qtc_symbols(labels["qtc"]) if "qtc" in labels else None
    rate = {"-": -RATE, "0": 0.0, "+": RATE}
    q1, q2, q3 = sym if sym else ("0", "0", "0")
    values = {"m1": m1, "m2": m2, "m3": rate[q3], "m4": speed[1] * rate[q2], "m5": speed[0] * rate[q1]}
    mean = np.array([values.get(m, rng.normal()) for m in group_metrics])
    std = np.array([spread.get(m, 0.3) for m in group_metrics])
    return mean + rng.normal(0.0, 0.3 * std), std


def _transition_prior(spec: ModelSpec, v: int, parent_config: tuple[int, ...]) -> np.ndarray:
    """Dirichlet concentration of one CPT row: sticky, with kinematic drift from a QTC parent."""
    var = spec.variables[v]
    n = len(var.labels)
    # RCC and QDC change by motion (below), hardly by jumps; a jump into contact would mostly land far apart
    alpha = np.full(n, {"rcc": 0.002, "qdc": 0.002}.get(_calculus(spec, v), 0.3))
    if _calculus(spec, v) == "qtc":  # hardly ever into a triple whose distance symbol contradicts q1, q2
        alpha = np.where(_qtc_consistent(var.labels), alpha, 0.01)
    parents = [spec.index(p) for p in var.parents]
    cfg = dict(zip(parents, parent_config, strict=True))
    own = cfg.get(v)
    if own is not None:
        alpha[own] += 20.0
    qtc_parent = next((u for u in parents if _calculus(spec, u) == "qtc"), None)
    sym = _qtc_symbols(spec.variables[qtc_parent].labels[cfg[qtc_parent]]) if qtc_parent is not None else None
    kind = _calculus(spec, v)
    if own is not None and sym is not None:
        q1, q2, q3 = sym
        if kind == "qdc":  # distance follows the sign of its rate (kinematics: x' = x + dt v)
            step = {"-": -1, "0": 0, "+": 1}[q3]
            alpha[int(np.clip(own + step, 0, n - 1))] += 6.0 if step else 0.0
        elif kind == "rcc":
            for to, weight in _rcc_moves(var.labels[own], q1, q2, q3):
                if to in var.labels:
                    alpha[var.labels.index(to)] += weight
    return alpha


def _rcc_moves(rel: str, q1: str, q2: str, q3: str) -> list[tuple[str, float]]:
    """Kinematically plausible RCC-5 changes from `rel` under QTC (q1, q2, q3), with Dirichlet weights."""
    w = RCC_MOVE_WEIGHTS
    if q3 == "-":  # approaching: into contact, and the one moving in becomes the contained one
        return {"DC": [("PO", w["touch"])],
                "PO": [("PP", w["enter"] if (q1, q2) == ("-", "0") else 0.0),
                       ("PPi", w["enter"] if (q1, q2) == ("0", "-") else 0.0)],
                "PP": [("EQ", w["match"])], "PPi": [("EQ", w["match"])]}.get(rel, [])
    if q3 == "+":  # receding: out of containment, out of contact
        return {"PO": [("DC", w["release"])], "PP": [("PO", w["leave"])], "PPi": [("PO", w["leave"])],
                "EQ": [("PO", w["leave"])]}.get(rel, [])
    return []


def _initial_prior(spec: ModelSpec, shape: tuple[int, ...]) -> np.ndarray:
    """Dirichlet concentration of the joint initial table: rarely a contradictory QTC triple, rarely a contact
    relation beyond very_close."""
    alpha = np.ones(shape)
    if spec.initial != "joint":
        return alpha
    kinds = [_calculus(spec, v) for v in range(len(spec.variables))]

    def along(v, values):  # values [n_v] broadcast along variable v's axis
        index = [1] * len(shape)
        index[v] = len(values)
        return np.asarray(values).reshape(index)

    if "qtc" in kinds:
        q = kinds.index("qtc")
        alpha = np.where(along(q, _qtc_consistent(spec.variables[q].labels)), alpha, 0.01)
    if "rcc" in kinds and "qdc" in kinds:
        r, d = kinds.index("rcc"), kinds.index("qdc")
        contact = along(r, [lab in CONTACT_SIGNATURE for lab in spec.variables[r].labels])
        beyond = along(d, np.arange(len(spec.variables[d].labels)) > 0)
        alpha = np.where(contact & beyond, 0.01, alpha)
    return alpha


def _random_cov(rng, std: np.ndarray) -> np.ndarray:
    """A random covariance [d, d]: mild random correlations, standard deviations std [d] x U(0.7, 1.3)."""
    d = len(std)
    a = rng.normal(size=(d, d)) * 0.3
    corr = a @ a.T + np.eye(d)
    dinv = 1 / np.sqrt(np.diag(corr))
    corr = corr * dinv[:, None] * dinv[None, :]
    s = std * rng.uniform(0.7, 1.3, size=d)
    return corr * s[:, None] * s[None, :]


PROBABILITY_FLOOR = 1e-6  # smallest probability of an allowed entry of a sampled table


def _floored(p: np.ndarray) -> np.ndarray:
    p = np.maximum(p, PROBABILITY_FLOOR)
    return p / p.sum()


def _check_spec_and_seed(spec, seed, where: str) -> None:
    if not isinstance(spec, ModelSpec):  # e.g. a preset's name: load_spec turns it into a spec
        raise QSRKError(f"{where}: spec: expected a ModelSpec (spec.load_spec(name) for a preset), got "
                        f"{type(spec).__name__} {spec!r:.60}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise QSRKError(f"{where}: seed: expected an integer >= 0, got {seed!r}")


def random_params(spec: ModelSpec, seed: int = 0) -> Params:
    """A random model that behaves like the calculi it names (rcc/qtc/qdc label columns); any spec works.

    Deterministic per seed; the metric signatures, dynamics and their physical reasons: the module docstring.
    """
    _check_spec_and_seed(spec, seed, "random_params")
    rng = np.random.default_rng(seed)
    initial = []
    for s, allowed in zip(initial_shapes(spec), initial_zero_masks(spec), strict=True):
        p = _floored(rng.dirichlet(_initial_prior(spec, s).reshape(-1))).reshape(s) * allowed  # state zeros: 0
        initial.append((p / p.sum()).astype(np.float32))
    zero_masks = transition_zero_masks(spec)
    transitions = []
    for v in range(len(spec.variables)):
        shape = transition_shape(spec, v)
        table = np.empty(shape)
        for cfg in np.ndindex(*shape[:-1]):
            # a floor: Dirichlet draws with small concentrations underflow to exact zeros, which would be
            # structural zeros the spec does not declare (and -inf under the Dirichlet priors of learning)
            row = np.maximum(rng.dirichlet(_transition_prior(spec, v, cfg)), PROBABILITY_FLOOR) * zero_masks[v][cfg]
            table[cfg] = row / row.sum()
        transitions.append(table.astype(np.float32))
    observations = []
    for g, group in enumerate(spec.observations):
        if group.kind == "threshold":
            observations.append(_random_threshold(group, rng))
            continue
        cfg_shape = group_config_shape(spec, g)
        given = tuple(spec.index(x) for x in group.given)
        d = len(group.metrics)
        mean = np.empty(cfg_shape + (d,))
        spread = np.empty(cfg_shape + (d,))
        for cfg in np.ndindex(*cfg_shape):
            mean[cfg], spread[cfg] = _semantic_signature(spec, group.metrics, given, cfg, rng)
        n_cfg = int(np.prod(cfg_shape))
        if group.covariance == "tied":  # one covariance for all configurations: the typical spreads
            cov = _random_cov(rng, np.array([METRIC_STD.get(m, 0.3) for m in group.metrics]))
        else:
            full = np.stack([_random_cov(rng, s) for s in spread.reshape(n_cfg, d)]).reshape(cfg_shape + (d, d))
            cov = {"full": full, "diag": np.diagonal(full, axis1=-2, axis2=-1),
                   "spherical": np.mean(np.diagonal(full, axis1=-2, axis2=-1), axis=-1)}[group.covariance]
        observations.append(_of_kind(group, mean, np.asarray(cov), rng))
    return Params(tuple(initial), tuple(transitions), tuple(observations))


def _random_threshold(group, rng) -> Threshold:
    """The rule's boundaries; noise a tenth and tails twice the typical interval width (x U(0.8, 1.25));
    with outliers, U(0.05, 0.2) of the steps with U(5, 15) times the noise."""
    b = np.asarray(group.rule.boundaries, dtype=np.float64)
    width = float(np.mean(np.diff(b))) if len(b) > 1 else max(abs(float(b[0])), 1.0)
    jitter = rng.uniform(0.8, 1.25, size=3)
    out = Threshold(b.astype(np.float32), np.float32(0.1 * width * jitter[0]),
                    (2.0 * width * jitter[1:]).astype(np.float32))
    if group.outliers:
        out = out._replace(outlier_weight=np.float32(rng.uniform(0.05, 0.2)),
                           outlier_scale=np.float32(rng.uniform(5.0, 15.0)))
    return out


def _of_kind(group, mean: np.ndarray, cov: np.ndarray, rng):
    """A group's parameters of its kind around one Gaussian per configuration (mean [*cfg, d], cov by kind):
    student_t: dof the spec's or U(3, 10); mixture: K components around the Gaussian, each with half its
    spread along a random direction and weights ~ Dirichlet(2)."""
    f32 = np.float32
    if group.kind == "gaussian":
        return Gaussian(mean.astype(f32), cov.astype(f32))
    cfg = mean.shape[:-1]
    if group.kind == "student_t":
        dof = np.full(cfg, group.dof) if group.dof is not None else rng.uniform(3.0, 10.0, size=cfg)
        return StudentT(mean.astype(f32), cov.astype(f32), dof.astype(f32))
    k, d = group.components, mean.shape[-1]
    full = np.asarray(full_covariance(group.covariance, cov, cfg, d))
    std = np.sqrt(np.diagonal(full, axis1=-2, axis2=-1))  # [*cfg, d]
    means = mean[..., None, :] + rng.normal(size=cfg + (k, d)) * std[..., None, :]
    if group.covariance == "tied":
        comp_cov = cov * 0.5
    else:
        comp_cov = np.broadcast_to(np.expand_dims(cov, len(cfg)), cfg + (k,) + cov.shape[len(cfg):]) * 0.5
    weights = rng.dirichlet(np.full(k, 2.0), size=cfg)
    return Mixture(weights.astype(f32), means.astype(f32), np.ascontiguousarray(comp_cov).astype(f32))


def draw_group(spec: ModelSpec, g: int, gp, config: np.ndarray, rng) -> np.ndarray:
    """Metrics of group g [N, d] drawn given its configurations config [N, n_given] (label indices)."""
    group = spec.observations[g]
    n, d = config.shape[0], len(group.metrics)
    cfg = tuple(config.T)
    if group.kind == "threshold":
        b, sigma, tails, w_out, r_out = (np.asarray(a, np.float64) for a in gp)
        interval = group.rule.interval_of_labels(spec.variable(group.given[0]).labels)[config[:, 0]]
        edges = np.concatenate([[b[0]], b, [b[-1]]])
        u = edges[interval] + rng.random(n) * (edges[interval + 1] - edges[interval])
        u = np.where(interval == 0, b[0] - rng.exponential(tails[0], n), u)
        u = np.where(interval == len(b), b[-1] + rng.exponential(tails[1], n), u)
        if group.outliers:  # a share w_out of the steps with r_out times the noise
            sigma = np.where(rng.random(n) < w_out, r_out * sigma, sigma)
        return (u + sigma * rng.normal(size=n))[:, None]
    comp = group_config_shape(spec, g)
    mean = np.asarray(gp.mean, dtype=np.float64)
    if group.kind == "mixture":
        comp = comp + (group.components,)
        w = np.asarray(gp.weights, np.float64)[cfg]
        k = _categorical(np.random.default_rng(rng.integers(2**32)), w / w.sum(-1, keepdims=True))
        cfg = cfg + (k,)
    full = np.asarray(full_covariance(group.covariance, np.asarray(gp.cov), comp, d), dtype=np.float64)
    chol = np.linalg.cholesky(full)[cfg] if full.ndim > 2 else np.linalg.cholesky(full)
    x = mean[cfg] + np.einsum("...ij,...j->...i", chol, rng.normal(size=(n, d)))
    if group.kind == "student_t":  # a Gaussian scaled by sqrt(nu / chi2_nu)
        nu = np.asarray(gp.dof, np.float64)[cfg]
        x = mean[cfg] + (x - mean[cfg]) * np.sqrt(nu / rng.chisquare(nu))[:, None]
    return x


def _categorical(rng, probs: np.ndarray) -> np.ndarray:
    """One draw per row of probs [N, n]."""
    c = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[0]) * c[:, -1]
    return np.minimum((u[:, None] > c).sum(-1), probs.shape[-1] - 1)


def sample(spec: ModelSpec, params: Params, num_sequences: int, num_steps: int, seed: int = 0,
           max_rejections: int = 100):
    """Draw labelled sequences: (labels [B, T, V] int32, metrics [B, T, M] float32, columns M).

    Ancestral sampling: z_1 ~ initial, z_t ~ prod_v T_v, m_t | z_t from the groups' densities (draw_group). Joint states
    declared impossible (state_zeros) are redrawn, i.e. each step samples the renormalised allowed chain.
    Every metric must belong to one group only (a product of groups over one metric is not generative).
    """
    _check_spec_and_seed(spec, seed, "sample")
    for name, n in (("num_sequences", num_sequences), ("num_steps", num_steps)):
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise QSRKError(f"sample: {name}: expected an integer >= 1, got {n!r}")
    validate_params(spec, params)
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
        x = draw_group(spec, g, params.observations[g], labels[..., given].reshape(-1, len(given)), rng)
        x = x.reshape(b, num_steps, -1)
        for i, m in enumerate(group.metrics):
            metrics[..., columns.index(m)] = x[..., i]
    return labels, metrics, columns
