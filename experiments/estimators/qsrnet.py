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
    source: the perception it reads ("segmenter", "true-masks" or "exact")."""

    name: str
    spec: Callable
    source: str = "segmenter"
    modes: tuple[str, ...] = ("filter", "smooth")

    def fit(self, train: list):
        """A qsr_kinematics Model: supervised counting (Dirichlet-smoothed transitions, Gaussian moments of the
        metrics per joint state) over every training video's steps; NaN metrics (an unseen object) are
        missing observations."""
        from qsr_kinematics.learning import fit

        return fit(self.spec(), input_tables(train, self.source), source=f"{self.name} training videos")

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        """The MAP label of each variable's marginal per step: p(z_t | m_1:t) (filter) or p(z_t | m_1:T)."""
        from qsr_kinematics.pipeline import predict

        table = input_tables(test, self.source)
        return as_predictions(table, predict(fitted, table, mode, source=f"{self.name} test videos"))


def qsrnet_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet", qsrnet)
