"""Gradient fitting with optax: parameters valid by construction, exact objectives from the engine.

Unconstrained form: CPT and initial logits (softmax over allowed entries; transition zeros and the initial
states the state zeros forbid stay exactly 0),
means as they are, covariances by Cholesky factor with log-diagonal (full, tied) or log-variances (diag,
spherical): Sigma = L L^T + 1e-6 I; the other observation kinds as learning.densities writes them (log sigma,
log tails, softplus dof, mixture logits), the same transforms as the densities' own M-step.
Objectives (maximised, full batch over all chunks, divided by the number of steps for the optimiser):
  generative      log p(m | theta) + log p(theta)
  discriminative  log p(m, labels | theta) - log p(m | theta) + log p(theta)   (labels clamp via the engine)
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from ..errors import QSRKError
from ..inference import Engine, check_inputs, engine_for, log_likelihood
from ..inference.precision import precise_jit
from ..params import (
    Params,
    initial_zero_masks,
    transition_zero_masks,
)
from ..spec import ModelSpec
from .densities import Floors, to_group
from .densities import to_unconstrained as to_unconstrained_group
from .em import Chunk, Prepared, prepare_source
from .priors import PriorOptions, log_prior

OBJECTIVES = ("generative", "discriminative")
JITTER = 1e-6


@dataclass(frozen=True)
class GradientOptions:
    max_iters: int = 200
    tol: float = 1e-5           # stop when the best objective gains less than tol per step over `patience`
    patience: int = 10
    learning_rate: float = 0.05
    objective: str = "generative"
    prior: PriorOptions = field(default_factory=PriorOptions)
    progress: bool = True

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise QSRKError(f"objective: expected one of {list(OBJECTIVES)}, got {self.objective!r}")
        if self.max_iters < 0 or self.learning_rate <= 0:
            raise QSRKError("gradient: expected max_iters >= 0 and learning_rate > 0")


def _floors(group) -> Floors:
    """The jitter of the module docstring as the densities' floors (metrics are standardised when fitted)."""
    d = len(group.metrics)
    return Floors(jnp.full(d, JITTER, jnp.float32), jnp.full(d, JITTER**0.5, jnp.float32))


def to_unconstrained(spec: ModelSpec, params: Params) -> dict:
    """Params -> a pytree of unconstrained arrays (see the module docstring; every observation kind through
    learning.densities, the same transforms as the densities' own fit)."""
    masks = transition_zero_masks(spec)
    u = {"initial": [jnp.log(jnp.maximum(jnp.asarray(p), 1e-30)) for p in params.initial],
         "transitions": [jnp.where(m > 0, jnp.log(jnp.maximum(jnp.asarray(t), 1e-30)), 0.0)
                         for t, m in zip(params.transitions, masks, strict=True)],
         "observations": []}
    for group, g in zip(spec.observations, params.observations, strict=True):
        u["observations"].append(to_unconstrained_group(group, g, _floors(group)))
    return u


def to_params(spec: ModelSpec, u: dict) -> Params:
    masks = transition_zero_masks(spec)
    initial = tuple(jax.nn.softmax(jnp.where(m > 0, x, -jnp.inf).reshape(-1)).reshape(x.shape)
                    for x, m in zip(u["initial"], initial_zero_masks(spec), strict=True))
    transitions = tuple(jax.nn.softmax(jnp.where(m > 0, x, -jnp.inf), axis=-1)
                        for x, m in zip(u["transitions"], masks, strict=True))
    obs = tuple(to_group(group, ug, _floors(group), None)
                for group, ug in zip(spec.observations, u["observations"], strict=True))
    return Params(initial, transitions, obs)


def _chunk_objective(engine: Engine, spec, u, metrics, lengths, labels, objective):
    """The chunk's objective through the engine's public log-likelihood, so that underflowing chunks take
    its exact log-space pass (finite values and gradients) instead of giving non-finite gradients."""
    params = to_params(spec, u)
    ll = log_likelihood(engine, params, metrics, lengths)
    if objective == "generative":
        return jnp.sum(ll)
    return jnp.sum(log_likelihood(engine, params, metrics, lengths, labels) - ll)


@functools.lru_cache(maxsize=16)
def _value_and_grad(engine: Engine, objective: str):
    fn = functools.partial(_chunk_objective, engine, engine.spec)
    return precise_jit(jax.value_and_grad(lambda u, m, n, lab: fn(u, m, n, lab, objective)))


@functools.lru_cache(maxsize=16)
def _prior_value_and_grad(engine: Engine, prior: PriorOptions):
    """(u, hyper) -> (log p(theta), its gradient wrt u), compiled once per spec and prior (run eagerly, it
    costs a fraction of a second per call)."""
    spec = engine.spec
    return precise_jit(jax.value_and_grad(lambda u, hyper: log_prior(spec, to_params(spec, u), hyper, prior)))


@functools.lru_cache(maxsize=16)
def _adam_step(learning_rate: float):
    """(optimiser, jitted step (u, state, grad, scale) -> (u, state)) with updates scale * grad (optax's update
    run eagerly costs about half a second per step)."""
    tx = optax.apply_if_finite(optax.adam(learning_rate), max_consecutive_errors=20)

    def step(u, state, grad, scale):
        updates, state = tx.update(jax.tree.map(lambda g: scale * g, grad), state, u)
        return optax.apply_updates(u, updates), state

    return tx, precise_jit(step)


def objective_value(spec, u, source, prepared, opt: GradientOptions, engine=None):
    """(objective, gradient wrt u, steps) summed over all chunks, log prior included."""
    engine = engine or engine_for(spec)
    vg = _value_and_grad(engine, opt.objective)
    total, grad, steps = 0.0, None, 0
    for chunk in source():
        m, lengths, labels = check_inputs(engine, chunk.metrics, chunk.lengths, chunk.labels)
        if opt.objective == "discriminative" and labels is None:
            raise QSRKError("objective 'discriminative' needs label columns in the data")
        v, g = vg(u, m, lengths, labels)
        total += float(v)
        grad = g if grad is None else jax.tree.map(jnp.add, grad, g)
        steps += int(np.sum(chunk.lengths))
    lp, g_lp = _prior_value_and_grad(engine, opt.prior)(u, prepared.hyper)
    return total + float(lp), jax.tree.map(jnp.add, grad, g_lp), steps


def fit_gradient(spec: ModelSpec, source: Callable[[], Iterable[Chunk]], init: Params,
                 options: GradientOptions | None = None, prepared: Prepared | None = None, desc: str = "gradient"):
    """Adam on the unconstrained parameters. Returns (best params, history {"objective": [...], ...})."""
    opt = options or GradientOptions()
    engine = engine_for(spec)
    prepared = prepared or prepare_source(spec, source)
    u = to_unconstrained(spec, init)
    tx, adam_step = _adam_step(float(opt.learning_rate))
    state = tx.init(u)
    hist = {"objective": [], "iterations": 0, "converged": False, "objective_kind": opt.objective}
    best, best_u, since = -np.inf, u, 0
    t0 = time.perf_counter()
    # disable=None: tqdm draws the bar on a terminal only (logs and captured stderr stay clean)
    with tqdm(total=opt.max_iters, desc=desc, leave=False, disable=None if opt.progress else True) as bar:
        for it in range(opt.max_iters + 1):
            value, grad, steps = objective_value(spec, u, source, prepared, opt, engine)
            hist["objective"].append(value)
            hist["steps"] = steps
            if np.isfinite(value) and value > best + opt.tol * steps:
                best, best_u, since = value, u, 0
            else:
                since += 1
                if np.isfinite(value) and value > best:
                    best, best_u = value, u
            bar.set_postfix(objective=f"{value:.6g}")
            if since >= opt.patience:
                hist["converged"] = True
                break
            if it == opt.max_iters:
                break
            u, state = adam_step(u, state, grad, jnp.float32(-1.0 / max(steps, 1)))  # minimise -objective per step
            hist["iterations"] = it + 1
            bar.update(1)
    hist["seconds"] = time.perf_counter() - t0
    hist["best_objective"] = best
    params = jax.tree.map(lambda a: np.asarray(a, np.float32), to_params(spec, best_u))
    return params, hist

