"""Optional Bayesian fit: NUTS over the CPTs (and initial tables) with the engine's exact marginal likelihood.

numpyro model: every CPT row ~ Dirichlet(1 + a) over its allowed entries, the Gaussians fixed at a point
estimate (MAP-EM from the start), and numpyro.factor("loglik", log p(m | theta)) with the discrete states summed
out exactly by the engine (no numpyro enumeration, no K x K factor). For small data: each NUTS step is a
gradient of the forward pass. Returns the posterior-mean CPTs and 95% credible intervals per entry.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.infer import MCMC, NUTS

from ..errors import QSRKError
from ..inference import check_inputs, engine_for, log_likelihood
from ..params import Params, initial_zero_masks, transition_zero_masks
from ..spec import ModelSpec
from .em import Chunk, EMOptions, Prepared, array_source, fit_em, prepare_source
from .priors import PriorOptions, log_prior


@dataclass(frozen=True)
class BayesOptions:
    num_samples: int = 200
    num_warmup: int = 200
    seed: int = 0
    prior: PriorOptions = field(default_factory=PriorOptions)
    progress: bool = True
    em_iters: int = 50   # MAP-EM first, for the fixed Gaussians and the chain's starting point
    tol: float = 1e-5

    def __post_init__(self):
        if self.num_samples < 1 or self.num_warmup < 0:
            raise QSRKError(f"bayes: expected num_samples (bayes_samples) >= 1 and num_warmup (bayes_warmup) >= 0, "
                            f"got {self.num_samples} and {self.num_warmup}")


def _row_groups(mask: np.ndarray):
    """Rows of a CPT grouped by their pattern of allowed entries: [(row indices, allowed columns)]."""
    n = mask.shape[-1]
    m = mask.reshape(-1, n) > 0
    return [(np.flatnonzero((m == p).all(-1)), np.flatnonzero(p)) for p in np.unique(m, axis=0)]


def _sample_table(name: str, shape, mask, a: float):
    n = shape[-1]
    rows = int(np.prod(shape[:-1]))
    table = jnp.zeros((rows, n))
    for i, (sel, cols) in enumerate(_row_groups(mask)):
        if len(cols) == 1:
            table = table.at[np.ix_(sel, cols)].set(1.0)
            continue
        x = numpyro.sample(f"{name}.{i}", dist.Dirichlet(jnp.full((len(sel), len(cols)), 1.0 + a)))
        table = table.at[np.ix_(sel, cols)].set(x)
    return table.reshape(shape)


def fit_bayes(spec: ModelSpec, chunk: Chunk, init: Params, options: BayesOptions | None = None,
              prepared: Prepared | None = None):
    """NUTS over CPTs. Returns (posterior-mean params, history {"log_posterior", "credible_intervals" {name:
    (lo [shape], hi [shape])}, "posterior_mean", "num_samples", "map_history"})."""
    opt = options or BayesOptions()
    source = array_source(chunk.metrics, chunk.lengths, chunk.labels, batch_size=len(chunk.lengths))
    prepared = prepared or prepare_source(spec, source)
    map_params, map_hist = fit_em(spec, source, init, EMOptions(opt.em_iters, opt.tol, len(chunk.lengths),
                                                                opt.prior, False, False), prepared)
    engine = engine_for(spec)
    m, lengths, labels = check_inputs(engine, chunk.metrics, chunk.lengths, chunk.labels)
    masks = transition_zero_masks(spec)
    init_masks = initial_zero_masks(spec)  # the initial states the state zeros forbid stay exactly 0
    a = opt.prior.pseudo_count
    observations = jax.tree.map(jnp.asarray, map_params.observations)

    def model():
        initial = tuple(_sample_table(f"initial{i}", (p.size,), init_masks[i].reshape(-1), a).reshape(p.shape)
                        for i, p in enumerate(map_params.initial))
        trans = tuple(_sample_table(f"T_{spec.variables[v].name}", t.shape, masks[v], a)
                      for v, t in enumerate(map_params.transitions))
        for v, t in enumerate(trans):
            numpyro.deterministic(f"cpt_{spec.variables[v].name}", t)
        for i, p in enumerate(initial):
            numpyro.deterministic(f"init_{i}", p)
        params = Params(initial, trans, observations)
        ll = log_likelihood(engine, params, m, lengths, labels)  # exact (log space) where float32 underflows
        numpyro.factor("loglik", jnp.sum(ll))

    # start the chain at the MAP CPTs
    start = {}
    for i, p in enumerate(map_params.initial):
        cols = np.flatnonzero(init_masks[i].reshape(-1))
        if len(cols) > 1:
            x = np.asarray(p).reshape(1, -1)[:, cols]
            start[f"initial{i}.0"] = jnp.asarray(x / x.sum(-1, keepdims=True))
    for v, t in enumerate(map_params.transitions):
        t = np.asarray(t).reshape(-1, t.shape[-1])
        for i, (sel, cols) in enumerate(_row_groups(masks[v])):
            if len(cols) > 1:
                x = t[np.ix_(sel, cols)]
                start[f"T_{spec.variables[v].name}.{i}"] = jnp.asarray(x / x.sum(-1, keepdims=True))
    mcmc = MCMC(NUTS(model, init_strategy=numpyro.infer.init_to_value(values=start)), num_warmup=opt.num_warmup,
                num_samples=opt.num_samples, progress_bar=opt.progress)
    mcmc.run(jax.random.PRNGKey(opt.seed))
    samples = mcmc.get_samples()
    intervals, means = {}, {}
    trans_mean = []
    for var in spec.variables:
        s = np.asarray(samples[f"cpt_{var.name}"])
        means[var.name] = s.mean(0)
        intervals[var.name] = (np.quantile(s, 0.025, axis=0), np.quantile(s, 0.975, axis=0))
        trans_mean.append((s.mean(0) / s.mean(0).sum(-1, keepdims=True)).astype(np.float32))
    init_mean = tuple((lambda s: (s.mean(0) / s.mean(0).sum()).astype(np.float32))(np.asarray(samples[f"init_{i}"]))
                      for i in range(len(map_params.initial)))
    params = Params(init_mean, tuple(trans_mean), map_params.observations)
    ll = float(jnp.sum(engine.log_likelihood(params, chunk.metrics, chunk.lengths, chunk.labels)))
    lp = float(log_prior(spec, params, prepared.hyper, opt.prior))
    hist = {"log_posterior": [ll + lp], "credible_intervals": intervals, "posterior_mean": means,
            "num_samples": opt.num_samples, "map_history": map_hist, "sequences": int(len(chunk.lengths)),
            "steps": int(np.sum(chunk.lengths)), "iterations": map_hist["iterations"]}
    return params, hist
