"""QSRNet: a DBN spec fitted supervised on the training videos' metrics with their exact labels, then run over
each test video's metrics (filtered online as in the paper, or smoothed). One class for every spec: the
paper's kinematic DBN (`qsr_kinematics.spec.qsrnet`, this module's row), the comparison model's independent
HMMs (comparison.py) and the oracle rows (oracles.py) differ only in the spec and the perception they read."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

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
        missing observations. With `by`: a ModelSet, each member fitted on the rows of its value."""
        from qsr_kinematics.learning import fit
        from qsr_kinematics.model_set import fit_by

        spec = self.spec()
        table, source = self._inputs(spec, train), f"{self.name} training videos"
        return fit(spec, table, source=source) if self.by is None else fit_by(spec, table, self.by, source=source)

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        """The MAP label of each variable's marginal per step: p(z_t | m_1:t) (filter) or p(z_t | m_1:T)."""
        from qsr_kinematics.pipeline import predict

        table = self._inputs(fitted.spec, test)  # a Model, or a ModelSet (by): pipeline.predict routes each pair
        return as_predictions(table, predict(fitted, table, mode, source=f"{self.name} test videos"))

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


def qsrnet_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet", qsrnet)
