"""qsr-kinematics: probabilistic qualitative spatial relations with a kinematic DBN in JAX.

The public names below are imported from their modules on first use (qsr_kinematics/lazy.py), so
`import qsr_kinematics` (and the `qsrk` commands that need no JAX) do not pay for JAX, numpyro, optax or
pandas; `from qsr_kinematics import fit` works as usual.
"""

from .lazy import lazy_exports

# module -> the public names it defines
_EXPORTS = {
    ".baseline": ("baseline_labels",),
    ".calculi": ("QDC_LABELS", "QTC27", "RCC5", "Thresholds", "threshold_labels"),
    ".errors": ("QSRKError",),
    ".inference": ("Engine", "FilterResult", "OnlineFilter", "OnlineFilterSet", "OnlineResult", "engine_for"),
    ".model_io": ("Model", "load_model", "save_model"),
    ".model_set": ("ModelSet", "fit_by"),
    ".params": ("Gaussian", "Params"),
    ".learning": ("fit",),
    ".pipeline": ("baseline_predict", "evaluate", "predict", "sample_tracks", "thresholds_predict"),
    ".sampling": ("random_params", "sample"),
    ".spec": ("ModelSpec", "ObservationGroup", "StateZero", "TransitionZero", "Variable", "independent_hmms",
              "qsrnet"),
    ".tracks": ("TrackBatch", "read_tracks", "tracks_to_batch", "validate_tracks", "write_tracks"),
    ".transforms": ("smooth_rates",),
}

__all__ = [
    "QDC_LABELS", "QTC27", "RCC5", "Thresholds", "threshold_labels", "QSRKError", "Engine", "FilterResult",
    "engine_for", "Model", "ModelSet", "fit_by", "load_model", "save_model", "OnlineFilter", "OnlineFilterSet",
    "OnlineResult", "Gaussian", "Params",
    "baseline_labels", "baseline_predict", "evaluate", "fit", "predict", "sample_tracks", "thresholds_predict", "random_params", "sample", "ModelSpec",
    "ObservationGroup", "StateZero", "TransitionZero", "Variable", "independent_hmms", "qsrnet", "TrackBatch",
    "read_tracks", "tracks_to_batch", "validate_tracks", "write_tracks", "smooth_rates",
]

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
