"""Self-describing model files: spec + parameters + format version in one .npz, written atomically."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import QSRKError
from .params import Gaussian, Params, validate_params
from .spec import ModelSpec

MODEL_FORMAT = 1


@dataclass
class Model:
    """A spec with its fitted parameters and free-form information (sample counts, fit method, ...)."""

    spec: ModelSpec
    params: Params
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        validate_params(self.spec, self.params, "model.params")  # validated when built, like the spec


def save_model(model: Model, path: str | os.PathLike) -> None:
    """Write `model` to `path` (.npz); a temporary file is renamed into place, so nothing is half-written."""
    path = Path(path)
    arrays = {"format": np.array(MODEL_FORMAT), "spec": np.array(model.spec.to_json(indent=None)),
              "info": np.array(json.dumps(_jsonable(model.info)))}
    for i, a in enumerate(model.params.initial):
        arrays[f"initial.{i}"] = np.asarray(a)
    for v, a in enumerate(model.params.transitions):
        arrays[f"transitions.{v}"] = np.asarray(a)
    for g, gp in enumerate(model.params.observations):
        arrays[f"observations.{g}.mean"] = np.asarray(gp.mean)
        arrays[f"observations.{g}.cov"] = np.asarray(gp.cov)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_model(path: str | os.PathLike) -> Model:
    """Read a model written by `save_model`; parameters come back bit-identical."""
    path = Path(path)
    if not path.exists():
        raise QSRKError(f"{path}: no such model file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise QSRKError(f"{path}: not a qsr-kinematics model file ({exc})") from exc
    if "format" not in data or "spec" not in data:
        raise QSRKError(f"{path}: not a qsr-kinematics model file (no format/spec entries)")
    if int(data["format"]) != MODEL_FORMAT:
        raise QSRKError(f"{path}: model format {int(data['format'])} is not supported (expected {MODEL_FORMAT})")
    spec = ModelSpec.from_json(str(data["spec"]))
    n_init = 1 if spec.initial == "joint" else len(spec.variables)
    try:
        params = Params(
            tuple(data[f"initial.{i}"] for i in range(n_init)),
            tuple(data[f"transitions.{v}"] for v in range(len(spec.variables))),
            tuple(Gaussian(data[f"observations.{g}.mean"], data[f"observations.{g}.cov"])
                  for g in range(len(spec.observations))),
        )
    except KeyError as exc:
        raise QSRKError(f"{path}: model file lacks the array {exc}") from exc
    validate_params(spec, params, source=str(path))
    return Model(spec, params, json.loads(str(data["info"])))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x
