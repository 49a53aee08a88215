"""The paper's comparison model (Table IV): three independent HMMs (`qsr_kinematics.spec.independent_hmms`) on the
same perceived metrics, fitted and filtered exactly as QSRNet (qsrnet.DBNEstimator): only the kinematics differ."""

from __future__ import annotations

from .qsrnet import DBNEstimator


def comparison_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import independent_hmms

    return DBNEstimator("Comparison model", independent_hmms)
