"""Online filtering for HAR code: one step for all object pairs at a time, as pure functions plus a class.

Pure (jit / vmap friendly; the state is a pytree you own):

    engine = engine_for(model.spec); tables = engine.tables(model.params, pattern_tables=True)
    state = online_init(engine, tables, num_pairs=20)
    state, out = online_step(engine, tables, state, metrics, active=None)   # metrics [pairs, M], NaN = missing
    out.marginals["R"]            # [pairs, n_R] = p(R_t | m_1:t)
    state = online_reset(engine, tables, state, pairs)                       # pairs: [pairs] bool

Convenience: `OnlineFilter(model, num_pairs).step(metrics)` keeps the state and maps label indices to names;
`OnlineFilterSet(model_set, groups)` does the same for a model set (one model per subject class, ...).

The state holds log p(z_t+1 | m_1:t) per pair, exactly, in log space. A step runs in linear space when that
is exact to float32 precision and in log space (log-sum-exp contractions) when it may not be (a normaliser
or a reachable state's prediction below float32's safe range, the test of `messages.forward_linear`), so a
state whose probability falls far below float32's range is never lost: the online filter equals the batch
filter at every extreme, not only on typical data. Pairs that are not `active` at a step
(not in view, not tracked yet) keep their state unchanged and report NaN marginals and a 0 log-likelihood.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import QSRKError
from ..params import Params
from .engine import Engine, Tables, engine_for
from .factored import finite_max, log_sum_product, safe_log, safe_logsumexp
from .functional import check_metric_dtype, check_values
from .messages import UNDERFLOW, _divide, _positive, lost_mass, variables_from_log, variables_in_carry
from .precision import precise_jit


class OnlineState(NamedTuple):
    """log_prior [pairs, K]: log p(z_t | m_1:t-1) of the next step (log p(z_1) after a reset);
    steps [pairs] int32: steps taken since the pair's last reset."""

    log_prior: jnp.ndarray
    steps: jnp.ndarray


class OnlineStep(NamedTuple):
    """One step's output: marginals {name: [pairs, n_v]} = p(v_t | m_1:t), labels {name: [pairs]} int32
    (argmax of the marginal, -1 for inactive pairs), log_likelihood [pairs] = log p(m_t | m_1:t-1),
    log_space [] bool: the step ran in log space."""

    marginals: dict
    labels: dict
    log_likelihood: jnp.ndarray
    log_space: jnp.ndarray


@functools.partial(precise_jit, static_argnames=("engine",))
def _tables_jit(engine: Engine, params: Params) -> Tables:
    """One compiled call (eager, the tables are a few hundred small ops, each compiled on first use)."""
    return engine.tables(params, pattern_tables=True)


def _tables(engine: Engine, tables_or_params) -> Tables:
    return _tables_jit(engine, tables_or_params) if isinstance(tables_or_params, Params) else tables_or_params


def _initial_log(engine: Engine, tables: Tables):
    return safe_log(engine.from_carry(tables.initial)).reshape(-1)  # [K]


def online_init(engine: Engine, tables: Tables | Params, num_pairs: int) -> OnlineState:
    """The state of `num_pairs` pairs before their first step."""
    if not isinstance(num_pairs, int | np.integer) or num_pairs < 1:
        raise QSRKError(f"num_pairs: expected a positive integer, got {num_pairs!r}")
    log_init = _initial_log(engine, _tables(engine, tables))
    return OnlineState(jnp.broadcast_to(log_init, (int(num_pairs), engine.num_states)),
                       jnp.zeros(int(num_pairs), jnp.int32))


def online_reset(engine: Engine, tables: Tables | Params, state: OnlineState, pairs) -> OnlineState:
    """Restart the pairs where `pairs` [pairs] is True from the initial distribution (e.g. a new track)."""
    pairs = jnp.asarray(pairs, bool)
    if pairs.shape != state.steps.shape:
        raise QSRKError(f"pairs: expected a bool mask of shape {list(state.steps.shape)}, got {list(pairs.shape)}")
    log_init = _initial_log(engine, _tables(engine, tables))
    return OnlineState(jnp.where(pairs[:, None], log_init[None], state.log_prior),
                       jnp.where(pairs, 0, state.steps))


def online_step(engine: Engine, tables: Tables | Params, state: OnlineState, metrics, active=None, labels=None):
    """Advance every active pair by one step: metrics [pairs, M] (spec column order, NaN = missing),
    active [pairs] bool (default all), labels [pairs, V] int (-1 free) clamping variables at this step (e.g.
    the spec's observed variables). Returns (new state, OnlineStep). Shapes are checked always; values (inf,
    label indices) when the arrays are concrete, as functional.check_inputs does for the batch functions."""
    pairs = state.steps.shape[0]
    if tuple(np.shape(state.log_prior)) != (pairs, engine.num_states):
        raise QSRKError(f"state.log_prior: expected shape [{pairs}, {engine.num_states}] (pairs, joint states of "
                        f"{engine.spec.name}), got {list(np.shape(state.log_prior))}; start it with online_init")
    m = len(engine.metric_columns)
    if not hasattr(metrics, "dtype"):
        metrics = np.asarray(metrics)
    check_metric_dtype(metrics.dtype)
    if tuple(np.shape(metrics)) != (pairs, m):
        raise QSRKError(f"metrics: expected shape [{pairs}, {m}] (pairs, columns {list(engine.metric_columns)}), "
                        f"got {list(np.shape(metrics))}")
    check_values(engine, metrics)
    if active is None:
        active = jnp.ones(pairs, bool)
    else:
        active = active if hasattr(active, "dtype") else np.asarray(active)
        if tuple(np.shape(active)) != (pairs,) or active.dtype != bool:  # 0.5 or "no" read as True
            raise QSRKError(f"active: expected a bool mask of shape [{pairs}], got {active.dtype} "
                            f"{list(np.shape(active))}")
    if labels is not None:
        if tuple(np.shape(labels)) != (pairs, len(engine.sizes)):
            raise QSRKError(f"labels: expected shape [{pairs}, {len(engine.sizes)}] (pairs, variables "
                            f"{list(engine.variable_names)}), got {list(np.shape(labels))}")
        if not jnp.issubdtype(jnp.result_type(labels), jnp.integer):
            raise QSRKError(f"labels: expected integers (-1 = free), got {jnp.result_type(labels)}")
        check_values(engine, labels=labels)
        labels = jnp.asarray(labels, jnp.int32)
    return _step(engine, _tables(engine, tables), state, jnp.asarray(metrics, jnp.float32), jnp.asarray(active, bool),
                 labels)


@functools.partial(precise_jit, static_argnames=("engine",))
def _step(engine: Engine, tables: Tables, state: OnlineState, x, active, labels=None):
    """The fast linear-space step, or, if it may have lost mass that matters (see messages.forward_linear),
    the same step in log space; both from the exact log prior in the state."""
    le = engine.evidence(tables, x[None], None if labels is None else labels[None])[0]  # [*carry]
    fast, lost = _linear_step(engine, tables, state.log_prior, le)
    use_log = jnp.any(lost & active)
    marg, logc, log_prior = jax.lax.cond(use_log,
                                         lambda: _log_step(engine, tables, state.log_prior, le), lambda: fast)
    log_prior = jnp.where(active[:, None], log_prior, state.log_prior)
    marg = {name: jnp.where(active[:, None], p, jnp.nan) for name, p in zip(engine.variable_names, marg, strict=True)}
    labels = {name: jnp.where(active, jnp.argmax(p, axis=-1), -1).astype(jnp.int32) for name, p in marg.items()}
    new = OnlineState(log_prior, state.steps + active.astype(jnp.int32))
    return new, OnlineStep(marg, labels, jnp.where(active, logc, 0.0), use_log)


def _linear_step(engine: Engine, tables: Tables, log_prior, le):
    """-> ((per-variable marginals [pairs, n_v], log c [pairs], next log prior [pairs, K]), lost [pairs])."""
    pairs = log_prior.shape[0]
    shape = (pairs,) + engine.sizes
    top = finite_max(log_prior, -1)
    rel = log_prior - top[:, None]
    flushed = jnp.any(jnp.isfinite(rel) & (rel < jnp.log(UNDERFLOW)), axis=-1)  # tiny states a log step left
    prior = engine.to_carry(jnp.exp(rel).reshape(shape))
    shift = finite_max(le, engine.state_axes)  # as messages._max_states: 0 where no state explains the step
    u = prior * jnp.exp(le - engine.per_sequence(shift))
    s = engine.sum_states(u)
    alpha = _divide(u, engine.per_sequence(_positive(s)))
    pred = engine.predict(tables, alpha)
    exact_support = engine.to_carry(jnp.isfinite(log_prior).reshape(shape).astype(u.dtype))
    lost = flushed | jax.lax.cond(tables.has_zeros,
                                  lambda: lost_mass(engine, s, pred, engine.reachable(tables, exact_support)),
                                  lambda: lost_mass(engine, s, pred))
    logc = jnp.log(_positive(s)) + shift + top
    return (variables_in_carry(engine, alpha), logc, safe_log(engine.from_carry(pred)).reshape(pairs, -1)), lost


def _log_step(engine: Engine, tables: Tables, log_prior, le):
    """-> (per-variable marginals [pairs, n_v], log c [pairs], next log prior [pairs, K]), in log space."""
    pairs = log_prior.shape[0]
    le = engine.from_carry(le).reshape(pairs, -1)
    shift = finite_max(le, -1)  # taken out first, as messages._log_step does: |e_t| ~ 1e9 drops the prior
    lu = log_prior + (le - shift[:, None])
    logc = safe_logsumexp(lu, axis=-1)
    ok = jnp.isfinite(logc)
    la = jnp.where(ok[:, None], lu - jnp.where(ok, logc, 0.0)[:, None], log_prior)
    logc = logc + shift
    shaped = la.reshape((pairs,) + engine.sizes) + engine.log_inv_norm(tables)
    nxt = log_sum_product(engine.forward_plan, tables.log_factors, shaped) + engine.log_mask()
    return variables_from_log(engine, la.reshape((pairs,) + engine.sizes)), logc, nxt.reshape(pairs, -1)


class OnlineResult(NamedTuple):
    """One step of `OnlineFilter`: per-variable marginals, MAP label names per label column, log p(m_t | .)."""

    marginals: dict             # variable name -> [pairs, n_v] float (NaN for inactive pairs)
    labels: dict                # label column (or variable name) -> [pairs] str ("" for inactive pairs)
    log_likelihood: np.ndarray  # [pairs] log p(m_t | m_1:t-1) of this step (0 for inactive pairs)
    log_space: bool             # this step ran in log space (exactness fallback)


def pairs_mask(pairs, num_pairs: int) -> np.ndarray:
    """[num_pairs] bool from pairs: None (all), a [num_pairs] bool mask, or a list of indices (checked)."""
    if pairs is None:
        return np.ones(num_pairs, bool)
    mask = np.asarray(pairs)
    if mask.dtype == bool:
        return mask
    idx = mask.astype(int).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= num_pairs):
        raise QSRKError(f"pairs: indices must be in 0..{num_pairs - 1}, got {idx.tolist()}")
    mask = np.zeros(num_pairs, bool)
    mask[idx] = True
    return mask


class OnlineFilter:
    """Exact filtering p(z_t | m_1:t) for `num_pairs` independent object pairs sharing one fitted model.

    A thin stateful wrapper over `online_init` / `online_step` / `online_reset`: the parameter tables are
    computed once, and the step is compiled once for these shapes (occlusions never recompile).
    """

    def __init__(self, model, num_pairs: int):
        if hasattr(model, "models") and hasattr(model, "by"):  # a model_set.ModelSet
            raise QSRKError(f"OnlineFilter: expected one Model, got a model set (one model per {model.by!r}); use "
                            f"OnlineFilterSet(model_set, groups) with each pair's value of {model.by!r}")
        self.model = model
        self.engine = engine_for(model.spec)
        self.tables = _tables_jit(self.engine, jax.tree.map(jnp.asarray, model.params))
        self.state = online_init(self.engine, self.tables, num_pairs)
        self.num_pairs = int(num_pairs)
        spec = model.spec
        self._columns = [v.label_column or v.name for v in spec.variables]
        self._labels = [np.asarray(tuple(v.labels) + ("",), dtype=object) for v in spec.variables]

    def _clamp(self, observed):
        """{column: [pairs] labels} -> labels [pairs, V] (None when the spec observes no variable)."""
        spec = self.model.spec
        wanted = [v for v in spec.variables if v.observed]
        if not wanted:
            if observed:
                raise QSRKError(f"observed: the spec {spec.name!r} has no observed variables, got {sorted(observed)}")
            return None
        observed = observed or {}
        labels = np.full((self.num_pairs, len(spec.variables)), -1, np.int32)
        for var in wanted:
            if var.label_column not in observed:
                raise QSRKError(f"observed: expected {var.label_column!r} (the observed variable {var.name}, values "
                                f"{list(var.labels)}), got {sorted(observed)}")
            values = list(observed[var.label_column])
            bad = [x for x in values if x not in var.labels]
            if len(values) != self.num_pairs or bad:
                raise QSRKError(f"observed[{var.label_column!r}]: expected {self.num_pairs} labels of "
                                f"{list(var.labels)}, got {len(values)} with {bad[:3]} unknown")
            labels[:, spec.index(var.name)] = [var.labels.index(x) for x in values]
        return labels

    def reset(self, pairs=None) -> None:
        """Forget the past of the given pairs ([pairs] bool or a list of indices; default all)."""
        self.state = online_reset(self.engine, self.tables, self.state, pairs_mask(pairs, self.num_pairs))

    def step(self, metrics, active=None, observed=None) -> OnlineResult:
        """Advance the active pairs by one step. metrics [pairs, M] in the spec's metric column order;
        observed: {label column: [pairs] label names} for the spec's observed variables (required when it
        has any; e.g. {"visibility": ["seen", "carried", ...]})."""
        x = np.asarray(metrics)  # online_step checks the dtype and the values, and converts
        self.state, out = online_step(self.engine, self.tables, self.state, x, active, self._clamp(observed))
        marg, idx, logc, used = jax.device_get((out.marginals, out.labels, out.log_likelihood, out.log_space))
        names = self.engine.variable_names
        return OnlineResult(
            dict(marg),
            {c: lab[idx[n]] for c, lab, n in zip(self._columns, self._labels, names, strict=True)},
            np.asarray(logc),
            bool(used),
        )


class OnlineFilterSet:
    """OnlineFilter for a model set (model_set.ModelSet): pair i is filtered by the member of groups[i], its
    value of the set's column (e.g. groups = ["hand", "human", ...] for a set fitted per subject).

    One OnlineFilter per member that has pairs; step, reset and the result are those of OnlineFilter, over
    all pairs in the given order."""

    def __init__(self, model_set, groups):
        groups = np.asarray([str(g) for g in groups], dtype=object)
        unknown = sorted(set(groups) - set(model_set.models))
        if len(groups) == 0 or unknown:
            raise QSRKError(f"groups: expected each pair's value of {model_set.by!r}, one of "
                            f"{sorted(model_set.models)}, got {len(groups)} values with {unknown} unknown")
        self.model_set, self.num_pairs = model_set, len(groups)
        self.members = {v: np.flatnonzero(groups == v) for v in dict.fromkeys(groups)}  # value -> its pairs
        self.filters = {v: OnlineFilter(model_set.models[v], len(idx)) for v, idx in self.members.items()}

    def _split(self, x, v):
        return None if x is None else np.asarray(x)[self.members[v]]

    def reset(self, pairs=None) -> None:
        """Forget the past of the given pairs ([pairs] bool or a list of indices; default all)."""
        mask = pairs_mask(pairs, self.num_pairs)
        for v, f in self.filters.items():
            f.reset(mask[self.members[v]])

    def step(self, metrics, active=None, observed=None) -> OnlineResult:
        """Advance the active pairs by one step (as OnlineFilter.step, over all pairs of every member)."""
        x = np.asarray(metrics)  # online_step checks the dtype and converts
        if x.ndim != 2 or x.shape[0] != self.num_pairs:
            raise QSRKError(f"metrics: expected [{self.num_pairs} pairs, metrics], got shape {list(x.shape)}")
        outs = {v: f.step(x[idx], self._split(active, v),
                          None if observed is None else {c: self._split(list(col), v) for c, col in observed.items()})
                for (v, f), idx in zip(self.filters.items(), self.members.values(), strict=True)}
        first = next(iter(outs.values()))
        marginals = {n: np.empty((self.num_pairs,) + m.shape[1:], m.dtype) for n, m in first.marginals.items()}
        labels = {c: np.empty(self.num_pairs, object) for c in first.labels}
        loglik = np.empty(self.num_pairs, first.log_likelihood.dtype)
        for v, out in outs.items():
            idx = self.members[v]
            for n in marginals:
                marginals[n][idx] = out.marginals[n]
            for c in labels:
                labels[c][idx] = out.labels[c]
            loglik[idx] = out.log_likelihood
        return OnlineResult(marginals, labels, loglik, any(out.log_space for out in outs.values()))
