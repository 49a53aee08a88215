"""QSRNet with other observation models (issue #10, beyond the paper; issue #11): the same kinematic DBN and
fitting, only the observation groups differ.
  "QSRNet, factored observations"  m1 | R, m2 | D, (m3, m4, m5) | Q: one Gaussian per variable's label, each
                                   calculus observed through the metric that defines it;
  "QSRNet, calculi observations"   `qsrnet(observations="calculi")`: noisy thresholds of m1, m2 and each QTC
                                   symbol's rate, with the contact group over m1..m5 (the choice docs/spec.md
                                   measures best on perceived metrics);
  "..., visibility"                the same with the observed visibility variable V (seen / unseen /
                                   never_seen: `qsrnet(visibility=True)`): being out of sight is evidence;
  "QSRNet, carry-forward, ..."     the segmenter's metrics with occlusion carry-forward (observations.py's
                                   "segmenter-carry"), scored on the same steps (issue #11, part 4);
  "QSRNet, carried both ways ..."  carried forward and back ("segmenter-carry-both"; offline: a step's metrics
                                   may come from a later frame);
  "QSRNet, hand attached ..."      carried both ways and the hidden hand carried with the human's centre
                                   ("segmenter-carry-attached");
  "..., one model per subject class"  one model fitted per subject class (the human's pairs, the hand's, the
                                   refrigerator's, the table's), each pair filtered by its subject's model."""

from __future__ import annotations

from .qsrnet import DBNEstimator


def factored_spec():
    """qsrnet()'s variables and dynamics; observations m1 | R, m2 | D, (m3, m4, m5) | Q (full covariances)."""
    from qsr_kinematics.spec import ModelSpec, ObservationGroup, qsrnet

    base = qsrnet()
    groups = (ObservationGroup("contact", ("m1",), ("R",), "full"),
              ObservationGroup("distance", ("m2",), ("D",), "full"),
              ObservationGroup("rates", ("m3", "m4", "m5"), ("Q",), "full"))
    return ModelSpec("qsrnet-factored", base.variables, groups, initial="joint")


def calculi_spec():
    from qsr_kinematics.calculi import METRICS
    from qsr_kinematics.spec import qsrnet

    return qsrnet(observations="calculi", contact_metrics=METRICS)


def factored_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, factored observations", factored_spec)


def calculi_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, calculi observations", calculi_spec)


def visibility_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, visibility", lambda: qsrnet(visibility=True))


def calculi_visibility_spec():
    from qsr_kinematics.calculi import METRICS
    from qsr_kinematics.spec import qsrnet

    return qsrnet(observations="calculi", contact_metrics=METRICS, visibility=True)


def calculi_visibility_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, calculi observations, visibility", calculi_visibility_spec)


def calculi_visibility_outliers_estimator() -> DBNEstimator:
    """The preset for perceived tables, qsrnet-calculi-visibility: the row above with two-scale threshold noise."""
    from qsr_kinematics.spec import load_spec

    return DBNEstimator("QSRNet, calculi observations, visibility, two-scale noise",
                        lambda: load_spec("qsrnet-calculi-visibility"))


def carry_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, carry-forward", qsrnet, source="segmenter-carry")


def carry_calculi_visibility_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, carry-forward, calculi observations, visibility", calculi_visibility_spec,
                        source="segmenter-carry")


def carry_both_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, carried both ways (offline)", qsrnet, source="segmenter-carry-both")


def carry_both_calculi_visibility_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import load_spec

    return DBNEstimator("QSRNet, carried both ways (offline), calculi observations, visibility, two-scale noise",
                        lambda: load_spec("qsrnet-calculi-visibility"), source="segmenter-carry-both")


def _calculi_preset():
    from qsr_kinematics.spec import load_spec

    return load_spec("qsrnet-calculi-visibility")


def per_subject_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, one model per subject class", qsrnet, by="subject")


def calculi_visibility_per_subject_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, calculi observations, visibility, two-scale noise, one model per subject class",
                        _calculi_preset, by="subject")


def attached_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, hand attached (offline)", qsrnet, source="segmenter-carry-attached")


def attached_per_subject_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, hand attached (offline), one model per subject class", qsrnet,
                        source="segmenter-carry-attached", by="subject")


def attached_calculi_visibility_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, hand attached (offline), calculi observations, visibility, two-scale noise",
                        _calculi_preset, source="segmenter-carry-attached")


def attached_calculi_visibility_per_subject_estimator() -> DBNEstimator:
    return DBNEstimator("QSRNet, hand attached (offline), calculi observations, visibility, two-scale noise, "
                        "one model per subject class", _calculi_preset, source="segmenter-carry-attached",
                        by="subject")
