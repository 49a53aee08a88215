"""Exact inference for a spec, compiled with JAX: the engine (static structure), pure functions over
(engine, params, arrays), and the online filter.

    engine = engine_for(spec)
    filter(engine, params, metrics).marginals["R"]      # [B, T, n_R]
"""

from .engine import Engine, Tables, engine_for
from .functional import (
    FilterResult,
    SmoothResult,
    ViterbiResult,
    check_inputs,
    filter,
    log_likelihood,
    smooth,
    viterbi,
)
from .online import (
    OnlineFilter,
    OnlineFilterSet,
    OnlineResult,
    OnlineState,
    OnlineStep,
    online_init,
    online_reset,
    online_step,
)

__all__ = [
    "Engine", "Tables", "engine_for", "FilterResult", "SmoothResult", "ViterbiResult", "check_inputs", "filter",
    "log_likelihood", "smooth", "viterbi", "OnlineFilter", "OnlineFilterSet", "OnlineResult", "OnlineState", "OnlineStep",
    "online_init", "online_reset", "online_step",
]
