"""World traces for the QSRlib-compatible calculi: dense [frames, objects, dim] arrays and their readers.

A `Trace` holds every object at every frame (QSRlib's QTC needs that too); a missing object is an error
that names the object and the frame, because the vectorised calculi work on complete [frames, pairs] grids.
Readers: a metric-track DataFrame (frame or t, object, x, y[, z][, xsize, ysize, zsize]), a QSRlib-style JSON
trace (timestamp -> object -> x, y, z, xsize, ysize, zsize) and a CSV laid out like QSRlib's `data1.csv`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import QSRKError, input_file

if TYPE_CHECKING:
    import pandas as pd

SIZE_COLUMNS = ("xsize", "ysize", "zsize")


@dataclass(frozen=True)
class Trace:
    """A complete world trace.

    times: [F] float, strictly increasing timestamps.
    names: the N object names, in the order of the object axis.
    centres: [F, N, D] float, D = 2 or 3.
    sizes: [F, N, D] float, full box extents along each axis, >= 0 (0 = a point, QSRlib's default).
    """

    times: np.ndarray
    names: tuple[str, ...]
    centres: np.ndarray
    sizes: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.centres.shape[-1])

    def __post_init__(self):
        t = np.asarray(self.times, dtype=float)
        c = np.asarray(self.centres, dtype=float)
        s = np.asarray(self.sizes, dtype=float)
        names = tuple(str(n) for n in self.names)
        if c.ndim != 3 or c.shape[-1] not in (2, 3):
            raise QSRKError(f"centres: expected shape [frames, objects, 2 or 3], got {list(c.shape)}")
        if s.shape != c.shape:
            raise QSRKError(f"sizes: expected shape {list(c.shape)} like centres, got {list(s.shape)}")
        if t.shape != (c.shape[0],):
            raise QSRKError(f"times: expected shape [{c.shape[0]}], got {list(t.shape)}")
        if len(names) != c.shape[1] or len(set(names)) != len(names):
            raise QSRKError(f"names: expected {c.shape[1]} distinct object names, got {list(names)}")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise QSRKError(f"times: expected strictly increasing timestamps, got {float(t[k])!r} "
                            f"then {float(t[k + 1])!r}")
        for arr, what in ((c, "centre"), (s, "size")):
            bad = ~np.isfinite(arr)
            if bad.any():
                f, o, d = (int(i) for i in np.argwhere(bad)[0])
                axis = "xyz"[d] if what == "centre" else SIZE_COLUMNS[d]
                raise QSRKError(f"{axis}: expected a finite number for object {names[o]!r} at t={float(t[f])!r}, "
                                f"got {float(arr[f, o, d])!r}")
        if np.any(s < 0):
            f, o, d = (int(i) for i in np.argwhere(s < 0)[0])
            raise QSRKError(f"{SIZE_COLUMNS[d]}: expected a box size >= 0 for object {names[o]!r} "
                            f"at t={float(t[f])!r}, got {float(s[f, o, d])!r}")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "sizes", s)
        object.__setattr__(self, "names", names)


def _missing_error(name: str, t) -> QSRKError:
    return QSRKError(f"object {name!r}: expected at every frame, missing at t={t!r}")


def from_records(records: Mapping[float, Mapping[str, Mapping[str, float]]], dim: int | None = None) -> Trace:
    """Trace from {timestamp: {object: {"x", "y"[, "z"][, "xsize", "ysize", "zsize"]}}} (QSRlib's JSON layout).

    dim: 2 or 3; by default 3 when any object has a "z", else 2. Missing sizes are 0 (points), as in QSRlib.
    """
    if not isinstance(records, Mapping) or not records:
        raise QSRKError(f"trace: expected a non-empty mapping timestamp -> objects, got {type(records).__name__}")
    try:
        stamps = sorted(records, key=float)
    except (TypeError, ValueError) as exc:
        raise QSRKError(f"trace: expected numeric timestamps, got {list(records)[:5]}") from exc
    names = sorted({str(o) for objs in records.values() for o in objs})
    if dim is None:
        dim = 3 if any("z" in st for objs in records.values() for st in objs.values()) else 2
    if dim not in (2, 3):
        raise QSRKError(f"dim: expected 2 or 3, got {dim!r}")
    frames = [records[ts] for ts in stamps]
    try:
        centres, sizes = _stack_regular(frames, names, dim)
    except _Irregular:
        centres, sizes = _stack_checked(frames, stamps, names, dim)
    return Trace(np.array([float(s) for s in stamps]), tuple(names), centres, sizes)


class _Irregular(Exception):
    """A trace the column-wise fast path does not take (missing cells, text, NaN): the checked path reads it."""


def _stack_regular(frames: list, names: list[str], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """[F, N, dim] centres and sizes, one numpy conversion per (object, field) column.

    This is the common trace (every object at every frame, numeric fields) and 10-20x faster than the cell by
    cell loop. Anything else raises _Irregular, so that `_stack_checked` gives its exact answer or error.
    """
    centres = np.empty((len(frames), len(names), dim))
    sizes = np.empty((len(frames), len(names), dim))
    try:
        for o, name in enumerate(names):
            states = [objs[name] for objs in frames]
            for d, key in enumerate("xyz"[:dim]):
                # a 2-D object in a 3-D trace sits at z = 0
                centres[:, o, d] = [st[key] for st in states] if key != "z" else [st.get("z", 0.0) for st in states]
            for d, key in enumerate(SIZE_COLUMNS[:dim]):
                sizes[:, o, d] = [st.get(key, 0.0) for st in states]
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _Irregular from exc
    if np.isnan(centres).any() or np.isnan(sizes).any():  # NaN sizes mean 0; NaN centres are an error
        raise _Irregular
    return centres, sizes


def _stack_checked(frames: list, stamps: list, names: list[str], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The same arrays cell by cell, with an error naming the first missing object or bad field."""
    centres = np.zeros((len(stamps), len(names), dim))
    sizes = np.zeros((len(stamps), len(names), dim))
    for f, (ts, objs) in enumerate(zip(stamps, frames, strict=True)):
        for o, name in enumerate(names):
            if name not in objs:
                raise _missing_error(name, float(ts))
            st = objs[name]
            for d, key in enumerate("xyz"[:dim]):
                if key not in st and key == "z":
                    continue  # a 2-D object in a 3-D trace sits at z = 0
                if key not in st:
                    raise QSRKError(f"{key}: expected for object {name!r} at t={float(ts)!r}, got {sorted(st)}")
                centres[f, o, d] = _number(st[key], key, name, ts)
            for d, key in enumerate(SIZE_COLUMNS[:dim]):
                v = st.get(key)
                # QSRlib treats an unset (NaN) size as 0, i.e. the object is a point.
                sizes[f, o, d] = 0.0 if v is None or (isinstance(v, float) and math.isnan(v)) else _number(
                    v, key, name, ts)
    return centres, sizes


def _number(v, key, name, ts) -> float:
    try:
        return float(v)
    except (TypeError, ValueError) as exc:
        raise QSRKError(f"{key}: expected a number for object {name!r} at t={float(ts)!r}, got {v!r}") from exc


def from_json(path_or_text: str | os.PathLike, dim: int | None = None) -> Trace:
    """Trace from a QSRlib-style JSON file (or JSON text): {"1.0": {"o1": {"x": .., "y": .., ...}, ...}, ...}.

    A top-level {"trace": {...}} wrapper is accepted too.
    """
    text = str(path_or_text)
    if not text.lstrip().startswith("{"):
        try:
            text = Path(path_or_text).read_text()
        except OSError as exc:
            raise QSRKError(f"{path_or_text}: cannot read trace: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise QSRKError(f"trace: expected JSON, got a parse error: {exc}") from exc
    if isinstance(data, Mapping) and set(data) == {"trace"}:
        data = data["trace"]
    return from_records(data, dim=dim)


_CSV_ROLES = {"o": "name", "agent": "name", "name": "name", "x": "x", "y": "y", "z": "z",
              "w": "xsize", "l": "ysize", "h": "zsize", "xsize": "xsize", "ysize": "ysize", "zsize": "zsize"}


def from_qsrlib_csv(path: str | os.PathLike) -> Trace:
    """Trace from a CSV laid out like QSRlib's data1.csv: groups of columns o<i>,x<i>,y<i>[,z<i>][,w<i>,l<i>[,h<i>]].

    Each group's name column holds the object's name; frame j (1-based row) has timestamp j.0, as in QSRlib's
    examples. `w` is the full x-extent, `l` the full y-extent, `h` the full z-extent (absent = 0, a point).
    """
    header, rows = _read_csv_rows(path)
    groups: dict[str, dict[str, int]] = {}
    for i, col in enumerate(header):
        m = re.fullmatch(r"([A-Za-z_]+?)(\d+)", col.strip())
        role = _CSV_ROLES.get(m.group(1).lower()) if m else None
        if role is None:
            raise QSRKError(f"{path}: column {col!r}: expected one of o<i>/agent<i>, x<i>, y<i>, z<i>, "
                            f"w<i>, l<i>, h<i>")
        if role in groups.get(m.group(2), {}):
            raise QSRKError(f"{path}: column {col!r}: object group {m.group(2)} has a {role} column already")
        groups.setdefault(m.group(2), {})[role] = i
    for gid, cols in groups.items():
        for need in ("name", "x", "y"):
            if need not in cols:
                raise QSRKError(f"{path}: object group {gid}: expected a {need} column, got "
                                f"{sorted(header[i] for i in cols.values())}")
    dim = 3 if any("z" in c for c in groups.values()) else 2
    dense = _dense_csv_trace(rows, list(groups.values()), dim)
    if dense is not None:
        return dense
    fields = [(cols["name"], [(role, i) for role, i in cols.items() if role != "name"]) for cols in groups.values()]
    records: dict[float, dict[str, dict[str, str]]] = {}
    for j, row in enumerate(rows, start=1):
        # an empty name cell: the object is absent at this frame (reported by from_records); an empty value
        # cell is an unset field
        records[float(j)] = {row[n]: {role: row[i] for role, i in values if row[i] != ""}
                             for n, values in fields if row[n] != ""}
    return from_records(records, dim=dim)


def _dense_csv_trace(rows: list[list[str]], groups: list[dict[str, int]], dim: int) -> Trace | None:
    """The common QSRlib CSV, read column by column: each group names one object on every row and fills every
    value cell. None for any other CSV, which goes through `from_records` (and its exact error messages).

    Same answer as the records route, 3-5x faster on 10,000 frames: no dict per (frame, object).
    """
    if not rows:
        return None
    columns = list(zip(*rows, strict=True))
    names = []
    for cols in groups:
        name = set(columns[cols["name"]])
        if len(name) != 1 or "" in name:
            return None
        names.append(name.pop())
    if len(set(names)) != len(names):
        return None
    fields = ("x", "y", "z")[:dim] + SIZE_COLUMNS[:dim]
    centres = np.zeros((len(rows), len(names), dim))  # an absent z or size column: 0, as in from_records
    sizes = np.zeros((len(rows), len(names), dim))
    for o, g in enumerate(sorted(range(len(names)), key=names.__getitem__)):
        for k, role in enumerate(fields):
            if role not in groups[g]:
                continue
            cells = columns[groups[g][role]]
            if "" in cells:
                return None
            try:
                values = list(map(float, cells))
            except ValueError:
                return None
            (centres if k < dim else sizes)[:, o, k % dim] = values
    return Trace(np.arange(1.0, len(rows) + 1.0), tuple(sorted(names)), centres, sizes)


def _read_csv_rows(path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a CSV as strings (blank lines skipped, short rows padded with empty cells)."""
    try:
        with open(path, newline="") as f:
            lines = [r for r in csv.reader(f) if r]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise QSRKError(f"{path}: cannot read CSV trace: {exc}") from exc
    if not lines:
        raise QSRKError(f"{path}: cannot read CSV trace: the file is empty")
    header, rows = lines[0], lines[1:]
    for j, row in enumerate(rows, start=2):
        if len(row) > len(header):
            raise QSRKError(f"{path}: line {j}: expected {len(header)} fields like the header, got {len(row)}")
        if len(row) < len(header):
            row.extend([""] * (len(header) - len(row)))
    return header, rows


def from_dataframe(df: pd.DataFrame, dim: int | None = None) -> Trace:
    """Trace from a metric-track table: one row per (frame, object) with columns frame or t, object, x, y[, z]
    and optionally xsize, ysize, zsize. Timestamps are `t` when present, else `frame`.
    """
    import pandas as pd  # only here: the JSON and QSRlib-CSV readers must not pay for it

    if not isinstance(df, pd.DataFrame):
        raise QSRKError(f"tracks: expected a pandas DataFrame, got {type(df).__name__}")
    time_col = "t" if "t" in df.columns else "frame" if "frame" in df.columns else None
    missing = [c for c in ("object", "x", "y") if c not in df.columns]
    if time_col is None or missing:
        raise QSRKError(f"tracks: expected columns frame or t, object, x, y; missing "
                        f"{missing + ([] if time_col else ['frame/t'])}, got {list(df.columns)}")
    if dim is None:
        dim = 3 if "z" in df.columns else 2
    axes = list("xyz"[:dim])
    if "z" in axes and "z" not in df.columns:
        raise QSRKError(f"z: expected a z column for dim=3, got {list(df.columns)}")
    dup = df.duplicated([time_col, "object"])
    if dup.any():
        r = df[dup].iloc[0]
        raise QSRKError(f"tracks: expected one row per ({time_col}, object), got a repeat of object "
                        f"{r['object']!r} at {time_col}={r[time_col]!r}")
    times = np.sort(pd.unique(df[time_col].astype(float)))
    names = tuple(sorted(pd.unique(df["object"].astype(str))))
    fi = np.searchsorted(times, df[time_col].astype(float).to_numpy())
    oi = np.searchsorted(np.array(names), df["object"].astype(str).to_numpy())
    present = np.zeros((len(times), len(names)), dtype=bool)
    present[fi, oi] = True
    if not present.all():
        f, o = (int(i) for i in np.argwhere(~present)[0])
        raise _missing_error(names[o], float(times[f]))
    centres = np.zeros((len(times), len(names), dim))
    sizes = np.zeros((len(times), len(names), dim))
    centres[fi, oi] = df[axes].astype(float).to_numpy()
    for d, col in enumerate(SIZE_COLUMNS[:dim]):
        if col in df.columns:
            sizes[fi, oi, d] = df[col].astype(float).fillna(0.0).to_numpy()
    return Trace(times, names, centres, sizes)


def to_records(trace: Trace) -> dict[str, dict[str, dict[str, float]]]:
    """The QSRlib-style JSON layout of a trace (inverse of `from_records`)."""
    keys = ("x", "y", "z")[: trace.dim] + SIZE_COLUMNS[: trace.dim]
    out = {}
    for f, t in enumerate(trace.times):
        out[repr(float(t))] = {
            n: dict(zip(keys, map(float, np.concatenate([trace.centres[f, o], trace.sizes[f, o]])), strict=True))
            for o, n in enumerate(trace.names)}
    return out


def load_trace(path: str | os.PathLike) -> Trace:
    """Read a .json (QSRlib-style) or .csv (QSRlib data1 layout, or a metric-track table) trace file."""
    p = input_file(path, "trace")
    suffix = p.suffix.lower()
    if suffix not in (".json", ".csv"):
        raise QSRKError(f"{p}: expected a .json or .csv trace, got suffix {suffix!r}")
    try:
        if suffix == ".json":
            return from_json(p)
        with open(p, newline="") as f:
            cols = [c.strip() for c in next(csv.reader(f), [])]
        if "object" in cols and ("t" in cols or "frame" in cols):
            from ..tracks import read_csv_table

            return from_dataframe(read_csv_table(p, ("object",)))  # an object may be called "NA" or "None"
        return from_qsrlib_csv(p)
    except QSRKError:
        raise
    except (ValueError, TypeError, AttributeError, KeyError, IndexError) as exc:  # not text, or the wrong layout
        raise QSRKError(f"{p}: cannot read the trace ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") \
            from None


def pair_indices(names: Sequence[str], pairs: Sequence[tuple[str, str]] | None = None) -> np.ndarray:
    """[P, 2] int indices of the ordered pairs: all ordered pairs of distinct objects (QSRlib's default, in
    object-name order) or the given (subject, object) names.
    """
    index = {n: i for i, n in enumerate(names)}
    if pairs is None:
        out = [(i, j) for i in range(len(names)) for j in range(len(names)) if i != j]
    else:
        out = []
        for p in pairs:
            if len(p) != 2:
                raise QSRKError(f"pairs: expected (subject, object) name pairs, got {p!r}")
            a, b = (str(x) for x in p)
            for n in (a, b):
                if n not in index:
                    raise QSRKError(f"pairs: object {n!r} is not in the trace; expected one of {list(names)}")
            if a == b:
                raise QSRKError(f"pairs: expected two different objects, got {a!r}:{b!r}")
            out.append((index[a], index[b]))
    return np.array(out, dtype=np.int64).reshape(-1, 2)
