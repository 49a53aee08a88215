"""QSRNet: a DBN spec fitted supervised on the training videos' metrics with their exact labels, then run over
each test video's metrics (filtered online as in the paper, or smoothed). One class for every spec: the
paper's kinematic DBN (`qsr_kinematics.spec.qsrnet`, this module's row), the comparison model's independent
HMMs (comparison.py) and the oracle rows (oracles.py) differ only in the spec and the perception they read."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from qsr_kinematics.errors import QSRKError

from . import as_predictions, input_tables


@dataclass(frozen=True)
class DBNEstimator:
    """name: the table row; spec: a zero-argument spec factory (e.g. qsr_kinematics.spec.qsrnet);
    source: the perception it reads (estimators.READS); by: a column of the metric table (e.g. "subject") to
    fit one model per value of (each pair filtered by the model of its value), None for one model. A spec with
    the observed visibility variable (`qsrnet(visibility=True)`) reads the "visibility" column, derived here
    from each table's since_seen columns (perception.visibility; exact metrics are always seen)."""

    name: str
    spec: Callable
    source: str = "segmenter"
    modes: tuple[str, ...] = ("filter", "smooth")
    by: str | None = None

    def fit(self, train: list):
        """A qsr_kinematics Model: supervised counting (Dirichlet-smoothed transitions, Gaussian moments of the
        metrics per joint state) over every training video's steps; NaN metrics (an unseen object) are
        missing observations. With `by`: {value: Model}, each fitted on the rows of that value."""
        spec = self.spec()
        return fit_per_value(spec, self._inputs(spec, train), self.by, f"{self.name} training videos")

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        """The MAP label of each variable's marginal per step: p(z_t | m_1:t) (filter) or p(z_t | m_1:T)."""
        spec = next(iter(fitted.values())).spec if isinstance(fitted, dict) else fitted.spec
        table = self._inputs(spec, test)
        return as_predictions(table, predict_per_value(fitted, table, mode, self.by, f"{self.name} test videos"))

    def _inputs(self, spec, videos: list) -> pd.DataFrame:
        table = input_tables(videos, self.source)
        if "visibility" in spec.label_sets:
            from perception.occlusion import visibility

            table = table.copy()
            if "since_seen_subject" in table.columns:
                table["visibility"] = visibility(table["since_seen_subject"], table["since_seen_object"])
            else:
                table["visibility"] = "seen"
        return table


def fit_per_value(spec, table: pd.DataFrame, by: str | None, source: str):
    """One supervised Model of `spec` on the table, or with `by` a column name, {value: Model} fitted on the rows
    of each value of that column (e.g. one model for the hand's pairs, one for the human's, ...)."""
    from qsr_kinematics.learning import fit

    if by is None:
        return fit(spec, table, source=source)
    if by not in table.columns:
        raise QSRKError(f"{source}: one model per {by!r}: no such column (the columns are {list(table.columns)})")
    return {value: fit(spec, rows, source=f"{source}, {by} {value}") for value, rows in table.groupby(by, sort=True)}


def predict_per_value(fitted, table: pd.DataFrame, mode: str, by: str | None, source: str) -> pd.DataFrame:
    """pipeline.predict with one Model, or with a {value: Model} from fit_per_value each row's value's model;
    rows in the table's order."""
    from qsr_kinematics.pipeline import predict

    if by is None:
        return predict(fitted, table, mode, source=source)
    unknown = sorted(set(table[by].unique()) - set(fitted))
    if unknown:
        raise QSRKError(f"{source}: no model for {by} {unknown}: the models are for {sorted(fitted)}")
    position = pd.Series(range(len(table)), index=table.index)
    parts = [predict(fitted[value], rows, mode, source=f"{source}, {by} {value}").set_axis(position[rows.index].to_numpy())
             for value, rows in table.groupby(by, sort=False)]
    return pd.concat(parts).sort_index().reset_index(drop=True)


def qsrnet_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet", qsrnet)
