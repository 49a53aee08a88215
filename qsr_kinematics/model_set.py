"""One model per value of a column: a ModelSet is fitted on, and applied to, each value's tracks apart.

Pairs of different kinds follow different laws: a hand moves where a table does not, and a table's items at
rest touch it (PO) where the refrigerator's contents are inside it (PPi), with the same surface metrics. One
model per subject class (`fit_by(spec, tracks, "subject")`, `qsrk fit --by subject`) lets each kind keep its
own dynamics and observation densities: on the perceived SimKitchen protocol (docs/spec.md) RCC 88.7 -> 98.1 %,
QDC 84.2 -> 85.7 % for the calculi preset with visibility. The members share one spec, so one engine runs
them all; each track (sequence, subject, object) is filtered by the model of its value of the column, which
must therefore be one value per track.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .errors import QSRKError
from .tracks import KEY_COLUMNS

if TYPE_CHECKING:
    from .spec import ModelSpec


@dataclass
class ModelSet:
    """models: {value of the column `by`: Model}, every member of one spec; info: free-form (how it was fitted)."""

    by: str
    models: dict
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        from .model_io import Model

        if not isinstance(self.by, str) or not self.by or self.by in ("t", "sequence"):
            raise QSRKError(f"model set: by: expected the name of a column that is one value per pair, such as "
                            f"'subject' (not 't', nor 'sequence': a model per recording predicts no other "
                            f"recording), got {self.by!r}")
        if not isinstance(self.models, dict) or not self.models:
            raise QSRKError(f"model set: models: expected a non-empty {{value: Model}} dict, got {self.models!r}")
        for value, model in self.models.items():
            if not isinstance(value, str) or not value:
                raise QSRKError(f"model set: models: expected non-empty text keys (values of column {self.by!r}), "
                                f"got {value!r}")
            if not isinstance(model, Model):
                raise QSRKError(f"model set: models[{value!r}]: expected a Model, got {type(model).__name__}")
        first, *rest = self.models.items()
        for value, model in rest:
            if model.spec != first[1].spec:
                raise QSRKError(f"model set: models[{value!r}]: expected the spec of models[{first[0]!r}] "
                                f"({first[1].spec.name!r}), got a different spec ({model.spec.name!r})")

    @property
    def spec(self) -> ModelSpec:
        """The members' common spec."""
        return next(iter(self.models.values())).spec

    def count_text(self) -> str:
        """'1 model' or 'N models' (for messages)."""
        n = len(self.models)
        return f"{n} model" if n == 1 else f"{n} models"


def split_by(tracks: pd.DataFrame, by: str, source: str = "tracks") -> dict:
    """{value (as text): rows of `tracks` with that value of column `by`}, in order of first appearance.

    The column must be present, without empty cells, and one value per track (sequence, subject, object): a
    track split between two models would lose its past at every switch."""
    if by not in tracks.columns:
        raise QSRKError(f"{source}: one model per value of {by!r}: no such column (the columns are "
                        f"{list(tracks.columns)})")
    values = tracks[by]
    empty = values.isna() | (values.astype(str).str.strip() == "")
    if empty.any():
        row = int(np.flatnonzero(empty.to_numpy())[0])
        raise QSRKError(f"{source}: column {by!r}: expected a value on every row (one model per value), got an "
                        f"empty cell in row {row}")
    text = values.astype(str)
    per_track = text.groupby([tracks[c] for c in KEY_COLUMNS], sort=False).nunique()
    mixed = per_track[per_track > 1]
    if len(mixed):
        seq, sub, obj = mixed.index[0]
        found = sorted(text[(tracks["sequence"] == seq) & (tracks["subject"] == sub) & (tracks["object"] == obj)]
                       .unique())
        raise QSRKError(f"{source}: column {by!r}: expected one value per track (sequence, subject, object), got "
                        f"{found} in track ({seq}, {sub}, {obj}); {len(mixed)} track(s) have more than one")
    return {value: tracks[text == value] for value in text.unique()}


def fit_by(spec: ModelSpec, tracks: pd.DataFrame | str | os.PathLike, by: str, method: str = "supervised", *,
           source: str = "tracks", **options) -> ModelSet:
    """A ModelSet: `learning.fit(spec, rows, method, **options)` on the rows of each value of column `by`
    (split_by's checks); `options` as for learning.fit (supervised settings, EM's init, restarts, ...). A path
    is read whole (read_tracks): each value's rows are fitted from memory, not streamed."""
    from .learning import fit

    if isinstance(tracks, str | os.PathLike):
        from .tracks import read_tracks

        source = str(tracks) if source == "tracks" else source
        tracks = read_tracks(tracks)
    if not isinstance(tracks, pd.DataFrame):
        raise QSRKError(f"{source}: one model per value of {by!r}: expected a track table (a DataFrame or a "
                        f".csv / .parquet path), got {type(tracks).__name__}")
    models = {value: fit(spec, rows, method, source=f"{source}, {by} {value}", **options)
              for value, rows in sorted(split_by(tracks, by, source).items())}
    return ModelSet(by, models, {"by": by, "method": method})  # tracks and steps: in each member's info


def apply_by(model_set: ModelSet, tracks: pd.DataFrame, run, source: str = "tracks") -> pd.DataFrame:
    """run(member Model, its rows, source) -> a table of those rows, for each value; the parts in the rows'
    order of `tracks`. Every value in the table needs a member (QSRKError naming the missing ones)."""
    groups = split_by(tracks.reset_index(drop=True), model_set.by, source)  # the index: row positions
    unknown = sorted(set(groups) - set(model_set.models))
    if unknown:
        raise QSRKError(f"{source}: column {model_set.by!r}: no model for {unknown}; the model set has models for "
                        f"{sorted(model_set.models)}")
    parts = [run(model_set.models[value], rows, f"{source}, {model_set.by} {value}").set_axis(rows.index)
             for value, rows in groups.items()]
    return pd.concat(parts).sort_index().reset_index(drop=True)


def describe_set(model_set: ModelSet, describe) -> str:
    """A set's summary: one line for the set, then for each value a "[column = value]" line and describe(member)."""
    lines = [f"model set: one {model_set.spec.name} model per value of column {model_set.by!r} "
             f"({model_set.count_text()}: {', '.join(model_set.models)})"]
    for value, model in model_set.models.items():
        lines.append(f"\n[{model_set.by} = {value}]")
        lines.append(describe(model))
    return "\n".join(lines)


__all__ = ["ModelSet", "split_by", "fit_by", "apply_by", "describe_set"]
