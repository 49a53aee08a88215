"""Self-describing model files: spec + parameters + format version in one .npz, written atomically; a model
set (one model per value of a column, model_set.py) as its members' entries in one file."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import QSRKError, input_file
from .outputs import atomic_output
from .params import GROUP_TYPES, Params, validate_params
from .spec import ModelSpec

MODEL_FORMAT = 1
PARAM_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))  # what save_model writes, what linalg takes


@dataclass
class Model:
    """A spec with its fitted parameters and free-form information (sample counts, fit method, ...)."""

    spec: ModelSpec
    params: Params
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        validate_params(self.spec, self.params, "model.params")  # validated when built, like the spec


def save_model(model, path: str | os.PathLike) -> None:
    """Write a Model or a ModelSet (model_set.py) to `path` (.npz) atomically (outputs.atomic_output: nothing
    half-written).

    The model (each member of a set) is first checked as load_model checks a file (validate_model), so no
    file is written that load_model, and hence no command, would refuse. A set's file holds its column and
    values under "set" and each member's entries under "member.<i>."."""
    from .model_set import ModelSet

    path = Path(path)
    if isinstance(model, ModelSet):
        arrays = {"format": np.array(MODEL_FORMAT), "info": np.array(json.dumps(_jsonable(model.info))),
                  "set": np.array(json.dumps({"by": model.by, "values": list(model.models)}))}
        for i, (value, member) in enumerate(model.models.items()):
            validate_model(member, source=f"{path}: {model.by} {value}")
            arrays.update(_model_entries(member, f"member.{i}."))
    elif isinstance(model, Model):
        validate_model(model, source=str(path))
        arrays = {"format": np.array(MODEL_FORMAT), **_model_entries(model, "")}
    else:
        raise QSRKError(f"{path}: expected a Model or a ModelSet to save, got {type(model).__name__}")
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # to the open file: given a name, savez appends ".npz" to one ending ".NPZ"


def _model_entries(model: Model, prefix: str) -> dict:
    """The archive entries of one model: spec, info and one array per parameter, each name after `prefix`."""
    arrays = {"spec": np.array(model.spec.to_json(indent=None)), "info": np.array(json.dumps(_jsonable(model.info)))}
    for i, a in enumerate(model.params.initial):
        arrays[f"initial.{i}"] = np.asarray(a)
    for v, a in enumerate(model.params.transitions):
        arrays[f"transitions.{v}"] = np.asarray(a)
    for g, gp in enumerate(model.params.observations):  # one array per field of the group's kind
        for name, a in zip(GROUP_TYPES[model.spec.observations[g].kind]._fields, gp, strict=True):
            arrays[f"observations.{g}.{name}"] = np.asarray(a)
    return {prefix + k: a for k, a in arrays.items()}


def validate_model(model: Model, source: str = "model") -> None:
    """The checks load_model runs on a file's parameters, on a model in memory (shapes, finite values, tables
    that sum to 1, positive definite covariances); raises QSRKError naming the array."""
    validate_params(model.spec, model.params, source=source)


ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a local file header, or an empty archive


def _group_array(data, key: str, kind_type, field: str):
    """A group's array from a model file; a field added to a kind later (Threshold's outlier fields) that an
    older file lacks takes the kind's default."""
    if key not in data and field in kind_type._field_defaults:
        return np.asarray(kind_type._field_defaults[field])
    return data[key]


def load_model(path: str | os.PathLike):
    """Read a Model (or a ModelSet: model_set.py) written by `save_model`; parameters come back bit-identical.
    Raises QSRKError for anything that is not a valid model file (never unpickles: model files hold plain
    arrays only)."""
    path = input_file(path, "model file")
    not_a_model = f"{path}: not a qsr-kinematics model file (expected the .npz archive written by qsrk fit"
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise QSRKError(f"{path}: cannot read the model file ({exc.strerror})") from None
    if head not in ZIP_MAGIC:
        raise QSRKError(f"{not_a_model}; got a file starting with {head!r})")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        # numpy's own messages here may suggest allow_pickle=True: never for a file of unknown origin
        reason = "it holds Python objects" if "pickle" in str(exc) else " ".join(str(exc).split())
        raise QSRKError(f"{not_a_model}; {reason})") from None
    if "format" not in data or ("spec" not in data and "set" not in data):
        raise QSRKError(f"{not_a_model}; it has no format/spec entries)")
    try:
        fmt = int(data["format"])
        if fmt != float(data["format"]):  # 1.7 is no format version, not format 1
            raise ValueError
    except (TypeError, ValueError):
        raise QSRKError(f"{path}: format: expected an integer, got {data['format']!r}") from None
    if fmt != MODEL_FORMAT:
        raise QSRKError(f"{path}: model format {fmt} is not supported (expected {MODEL_FORMAT})")
    for name in data:
        dtype = data[name].dtype
        if name.rsplit(".", 1)[-1] not in ("format", "spec", "info", "set") and dtype not in PARAM_DTYPES \
                and dtype.kind not in "iu":
            raise QSRKError(f"{path}: {name}: expected float32 or float64 numbers, got dtype {dtype}")
    if "set" not in data:
        return _model_from_entries(data, "", str(path))
    from .model_set import ModelSet

    layout = _json_entry(data, "set", path)
    if not (isinstance(layout, dict) and isinstance(layout.get("by"), str) and isinstance(layout.get("values"), list)
            and layout["values"] and all(isinstance(v, str) for v in layout["values"])
            and len(set(layout["values"])) == len(layout["values"])):
        raise QSRKError(f"{path}: set: expected {{\"by\": column, \"values\": [distinct text, ...]}}, got "
                        f"{layout!r}")
    members = {value: _model_from_entries(data, f"member.{i}.", f"{path}: {layout['by']} {value}")
               for i, value in enumerate(layout["values"])}
    info = _json_entry(data, "info", path)
    if not isinstance(info, dict):
        raise QSRKError(f"{path}: info: expected a JSON object, got {type(info).__name__}")
    try:
        return ModelSet(layout["by"], members, info)
    except QSRKError as exc:
        raise QSRKError(f"{path}: {exc}") from None


def _json_entry(data: dict, key: str, path) -> object:
    try:
        return json.loads(str(data.get(key, "{}")))
    except ValueError as exc:
        raise QSRKError(f"{path}: {key}: expected JSON, got {exc}") from None


def _model_from_entries(data: dict, prefix: str, source: str) -> Model:
    """One model from the entries named `prefix`spec, `prefix`initial.0, ... of a model file (_model_entries)."""
    if prefix + "spec" not in data:
        raise QSRKError(f"{source}: model file lacks the entry {prefix + 'spec'!r}")
    try:
        spec = ModelSpec.from_json(str(data[prefix + "spec"]))
    except QSRKError as exc:
        raise QSRKError(f"{source}: spec: {exc}") from None
    except Exception as exc:  # a damaged spec entry: whatever from_json trips over
        raise QSRKError(f"{source}: spec: not a valid model spec ({type(exc).__name__}: {exc})") from None
    n_init = 1 if spec.initial == "joint" else len(spec.variables)
    try:
        params = Params(
            tuple(data[f"{prefix}initial.{i}"] for i in range(n_init)),
            tuple(data[f"{prefix}transitions.{v}"] for v in range(len(spec.variables))),
            tuple(GROUP_TYPES[group.kind](*(_group_array(data, f"{prefix}observations.{g}.{name}",
                                                         GROUP_TYPES[group.kind], name)
                                            for name in GROUP_TYPES[group.kind]._fields))
                  for g, group in enumerate(spec.observations)),
        )
    except KeyError as exc:
        raise QSRKError(f"{source}: model file lacks the array {exc}") from exc
    validate_params(spec, params, source=source)
    info = _json_entry(data, prefix + "info", source)
    if not isinstance(info, dict):
        raise QSRKError(f"{source}: info: expected a JSON object, got {type(info).__name__}")
    return Model(spec, params, info)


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
