"""qsr-kinematics: probabilistic qualitative spatial relations with a kinematic DBN in JAX."""

from .calculi import QDC_LABELS, QTC27, RCC5, Thresholds, threshold_labels
from .errors import QSRKError
from .inference import Engine, FilterResult, OnlineFilter, OnlineResult, engine_for
from .model_io import Model, load_model, save_model
from .params import Gaussian, Params
from .pipeline import evaluate, fit, predict, sample_tracks, thresholds_predict
from .sampling import random_params, sample
from .spec import ModelSpec, ObservationGroup, StateZero, TransitionZero, Variable, independent_hmms, qsrnet
from .tracks import TrackBatch, read_tracks, tracks_to_batch, validate_tracks, write_tracks

__all__ = [
    "QDC_LABELS", "QTC27", "RCC5", "Thresholds", "threshold_labels", "QSRKError", "Engine", "FilterResult",
    "engine_for", "Model", "load_model", "save_model", "OnlineFilter", "OnlineResult", "Gaussian", "Params",
    "evaluate", "fit", "predict", "sample_tracks", "thresholds_predict", "random_params", "sample", "ModelSpec",
    "ObservationGroup", "StateZero", "TransitionZero", "Variable", "independent_hmms", "qsrnet", "TrackBatch",
    "read_tracks", "tracks_to_batch", "validate_tracks", "write_tracks",
]
