"""Online filtering for HAR code: one step for all object pairs at a time, compiled once.

    f = OnlineFilter(model, num_pairs=20)
    out = f.step(metrics)     # metrics [pairs, M], NaN allowed
    out.marginals["R"]        # [pairs, n_R] = p(R_t | m_1:t)
    out.labels["rcc"]         # [pairs] MAP label of each variable's marginal
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import emissions
from .errors import QSRKError
from .factored import stage_factors
from .inference import engine_for
from .model_io import Model
from .params import full_covariance, group_config_shape


class OnlineResult(NamedTuple):
    """One online step: per-variable marginals, MAP labels per label column, log p(m_t | m_1:t-1)."""

    marginals: dict      # variable name -> [pairs, n_v] float
    labels: dict         # label column (or variable name) -> [pairs] str, argmax of the marginal
    log_likelihood: np.ndarray  # [pairs] log p(m_t | m_1:t-1) of this step


class OnlineFilter:
    """Exact filtering p(z_t | m_1:t) for `num_pairs` independent object pairs sharing one fitted model.

    The emission coefficients of every missingness pattern and the transition factors are computed once
    here; `step` runs one jitted function of fixed shapes, so it never recompiles.
    """

    def __init__(self, model: Model, num_pairs: int):
        if not isinstance(num_pairs, int | np.integer) or num_pairs < 1:
            raise QSRKError(f"num_pairs: expected a positive integer, got {num_pairs!r}")
        self.model = model
        self.num_pairs = int(num_pairs)
        self.engine = engine = engine_for(model.spec)
        spec, params = model.spec, model.params
        self._factors = stage_factors(engine.forward_plan, spec, tuple(jnp.asarray(t) for t in params.transitions),
                                      schedule=engine.forward_schedule)
        coefs = []
        for g, group in enumerate(spec.observations):
            d = len(group.metrics)
            cfg = group_config_shape(spec, g)
            mean = jnp.asarray(params.observations[g].mean).reshape(-1, d)
            cov = full_covariance(group.covariance, jnp.asarray(params.observations[g].cov), cfg, d).reshape(-1, d, d)
            coefs.append(emissions.group_coefficients(mean, cov, emissions.all_patterns(d)))
        self._coefs = tuple(coefs)
        initial = engine.initial_joint(params)
        self._initial = engine.to_carry(jnp.broadcast_to((initial / jnp.sum(initial)).reshape(engine.sizes),
                                                         (self.num_pairs,) + engine.sizes))
        # Compiled ahead of time for these shapes: a step can never trigger a recompilation.
        example = (self._initial, jnp.asarray(False), jnp.zeros((self.num_pairs, len(engine.metric_columns)),
                                                                 jnp.float32))
        self._step_fast = jax.jit(self._step_impl, static_argnames="robust").lower(*example, robust=False).compile()
        self._step_robust = jax.jit(self._step_impl, static_argnames="robust").lower(*example, robust=True).compile()
        self._names = [v.label_column or v.name for v in spec.variables]
        self._labels = [np.asarray(v.labels, dtype=object) for v in spec.variables]
        ends = np.cumsum(engine.sizes)
        self._slices = [(v.name, int(e - n), int(e)) for v, n, e in zip(spec.variables, engine.sizes, ends,
                                                                          strict=True)]
        self._true = jnp.asarray(True)
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next step starts from the initial distribution."""
        self._alpha = self._initial
        self._started = jnp.asarray(False)

    def _emissions(self, x):
        spec, engine = self.model.spec, self.engine
        nvar = len(engine.sizes)
        total = jnp.zeros((x.shape[0],) + (1,) * nvar, x.dtype)
        for g in range(len(spec.observations)):
            centre, w = self._coefs[g]
            ll = emissions.loglik_gathered(x[:, engine.group_metric_index[g]], centre, w)
            given = engine.group_given_index[g]
            ll = ll.reshape((x.shape[0],) + group_config_shape(spec, g))
            order = sorted(range(len(given)), key=lambda i: given[i])
            ll = jnp.transpose(ll, (0,) + tuple(1 + i for i in order))
            shape = [engine.sizes[v] if v in given else 1 for v in range(nvar)]
            total = total + ll.reshape((x.shape[0],) + tuple(shape))
        return engine.to_carry(jnp.broadcast_to(total, (x.shape[0],) + engine.sizes))

    def _step_impl(self, alpha, started, x, robust):
        engine = self.engine
        le = self._emissions(x)
        prior = jnp.where(started, engine._predict(self._factors, alpha), self._initial)
        evidence = engine._evidence(le[None], robust)
        new, logc, under = engine._normalise(prior, tuple(e[0] for e in evidence))
        joint = engine.from_carry(new).reshape(x.shape[0], -1)
        marg = engine.variable_marginals(joint)
        # one packed array and the MAP indices: a single device-to-host transfer per step
        best = jnp.stack([jnp.argmax(m, axis=-1) for m in marg], axis=-1)
        return new, logc, jnp.any(under), jnp.concatenate(marg, axis=-1), best

    def step(self, metrics) -> OnlineResult:
        """Advance every pair by one time step. metrics [pairs, M] in the spec's metric column order."""
        x = np.asarray(metrics, dtype=np.float32)
        m = len(self.engine.metric_columns)
        if x.shape != (self.num_pairs, m):
            raise QSRKError(f"metrics: expected shape [{self.num_pairs}, {m}] (pairs, columns "
                            f"{list(self.engine.metric_columns)}), got {list(x.shape)}")
        if np.isinf(x).any():
            raise QSRKError("metrics: contains inf; use NaN for a missing metric")
        alpha, logc, under, packed, best = self._step_fast(self._alpha, self._started, x)
        if bool(under):  # every reachable state's scaled likelihood underflowed: redo the step in log space
            alpha, logc, _, packed, best = self._step_robust(self._alpha, self._started, x)
        self._alpha = alpha
        self._started = self._true
        packed, best, logc = jax.device_get((packed, best, logc))
        return OnlineResult(
            {n: packed[:, a:b] for n, a, b in self._slices},
            {c: lab[best[:, v]] for v, (c, lab) in enumerate(zip(self._names, self._labels, strict=True))},
            logc,
        )
