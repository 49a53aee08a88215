import json

import pytest
from specs import ALL_SMALL

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.spec import ModelSpec, independent_hmms, load_spec, qsrnet


@pytest.mark.parametrize("spec", ALL_SMALL + [qsrnet(), independent_hmms()], ids=lambda s: s.name)
def test_json_round_trip(spec):
    assert ModelSpec.from_json(spec.to_json()) == spec


def test_presets():
    s = qsrnet()
    assert s.num_states == 675 and s.metric_columns == ("m1", "m2", "m3", "m4", "m5")
    assert [v.parents for v in s.variables] == [("R", "Q"), ("Q",), ("D", "Q")]
    assert s.label_sets.keys() == {"rcc", "qtc", "qdc"}
    ind = independent_hmms()
    assert [v.parents for v in ind.variables] == [("R",), ("Q",), ("D",)]
    assert [g.given for g in ind.observations] == [("R",), ("Q",), ("D",)]


def _bad(mutate):
    d = json.loads(qsrnet().to_json())
    mutate(d)
    return d


@pytest.mark.parametrize("mutate,message", [
    (lambda d: d["variables"][0].update(parents=["R", "X"]), "parent 'X' is not a declared variable"),
    (lambda d: d["variables"][0].update(parents=["R@t"]), "same-slice edge"),
    (lambda d: d["variables"][0].update(labels=[]), "expected at least one label"),
    (lambda d: d["variables"][0].update(labels=["DC", "DC"]), "duplicate label"),
    (lambda d: d["variables"][1].update(name="R"), "declared 2 times"),
    (lambda d: d["observations"][0].update(metrics=["m1", "m1"]), "named 2 times"),
    (lambda d: d["observations"][0].update(given=["Z"]), "'Z' is not a declared variable"),
    (lambda d: d["observations"][0].update(covariance="banded"), "covariance: expected one of"),
    (lambda d: d.update(max_joint_states=100), "above max_joint_states = 100"),
    (lambda d: d.update(initial="uniform"), "spec.initial"),
    (lambda d: d.update(colour="red"), "unknown field"),
    (lambda d: d["variables"][0].pop("labels"), "missing field 'labels'"),
    (lambda d: d.update(transition_zeros=[{"variable": "R", "to": "XX"}]), "'XX' is not a label of R"),
    (lambda d: d.update(transition_zeros=[{"variable": "R", "to": "PO", "when": {"D": "close"}}]),
     "'D' is not a parent of R"),
    (lambda d: d.update(state_zeros=[{"state": {"R": "DC", "Q": "x"}}]), "'x' is not a label of Q"),
])
def test_validation_messages(mutate, message):
    with pytest.raises(QSRKError, match=message):
        ModelSpec.from_dict(_bad(mutate))


def test_custom_calculi_and_extra_metrics(tmp_path):
    d = {"name": "rcc3", "variables": [
        {"name": "R", "labels": ["DC", "PO", "PP"], "parents": ["R", "Q"], "label_column": "rcc"},
        {"name": "Q", "labels": ["-", "0", "+"], "parents": ["Q"], "label_column": "qtc"},
        {"name": "C", "labels": ["N", "E", "S", "W"], "parents": ["C"], "label_column": "cardinal"}],
        "observations": [{"name": "g", "metrics": ["m1", "m3", "containment"], "given": ["R", "Q"]},
                         {"name": "h", "metrics": ["bearing"], "given": ["C"], "covariance": "spherical"}]}
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(d))
    s = load_spec(str(p))
    assert s.num_states == 36 and s.metric_columns == ("m1", "m3", "containment", "bearing")
    with pytest.raises(QSRKError, match="neither a preset"):
        load_spec("no-such-spec")
    p.write_text("{not json")
    with pytest.raises(QSRKError, match="not valid JSON"):
        load_spec(str(p))
