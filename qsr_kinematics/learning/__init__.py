"""Learning the parameters of a spec: one entry point, `fit(spec, data, method=...)`.

    fit.py             the entry point: methods, initialisations, restarts, the fitted-model check
    kmeans.py          the data-driven start: per-variable k-means on the metrics of its observation groups
    supervised.py      counting with Dirichlet pseudo-counts and Gaussian moments (labelled data)
    em.py              MAP-EM (semi-supervised where labels are present), streamed over chunks
    expected_counts.py the E-step: forward filter + hand-written backward pass
    gradient.py        optax on the marginal or conditional log-likelihood
    bayes.py           NUTS over the CPTs with the engine's exact marginal likelihood
    priors.py          Dirichlet / normal-inverse-Wishart priors and MAP updates
    streaming.py       a Parquet table as a chunked data source

Names are imported on first use, so `import qsr_kinematics.learning` costs nothing until a fit runs.
"""

from ..lazy import lazy_exports

_EXPORTS = {
    ".fit": ("fit", "describe_model", "initial_params", "threshold_pseudo_labels"),
    ".kmeans": ("kmeans_pseudo_labels",),
    ".supervised": ("SupervisedOptions", "count_statistics", "fit_supervised"),
    ".priors": ("PriorOptions",),
    ".em": ("EMOptions", "array_source", "estep", "fit_em", "mstep"),
    ".streaming": ("parquet_source",),
}

__all__ = [name for names in _EXPORTS.values() for name in names]

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
