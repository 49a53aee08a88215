import itertools
import json

import numpy as np
import pytest
from specs import ALL_SMALL

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.spec import ModelSpec, StateZero, TransitionZero, independent_hmms, load_spec, qsrnet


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
    (lambda d: d.update(max_joint_states="20000"), r"max_joint_states: expected a positive whole number, got '20000'"),
    (lambda d: d.update(max_joint_states=True), "max_joint_states: expected a positive whole number, got True"),
    (lambda d: d["variables"][0].update(label_column="t"), r"label_column: expected a column name other than the "
                                                             r"row key columns .*, got 't'"),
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


RCC = ["DC", "PO", "EQ", "PP", "PPi"]


@pytest.mark.parametrize("mutate,message", [
    # a CPT row with every child value forbidden: the variable and the parent values of the row are named
    (lambda d: d.update(transition_zeros=[{"variable": "R", "to": r, "when": {"R": "PP", "Q": "0,0,0"}}
                                          for r in RCC]),
     r"spec.transition_zeros\[0, 1, 2, 3, 4\]: every value of R' .* is declared impossible when R=PP, Q=0,0,0"),
    (lambda d: d.update(transition_zeros=[{"variable": "R", "to": "EQ"}] +
                        [{"variable": "R", "to": r, "when": {"R": "DC"}} for r in ("DC", "PO", "PP", "PPi")]),
     r"spec.transition_zeros\[0, 1, 2, 3, 4\]: every value of R' .* impossible when R=DC, Q=-,-,-"),
    # state zeros forbidding every joint state
    (lambda d: d.update(state_zeros=[{"state": {"R": r}} for r in RCC]),
     "spec.state_zeros: all 675 joint states are declared impossible"),
    # a dead end: from R = PP the transition zeros allow only R' = EQ, and EQ is a state zero
    (lambda d: d.update(state_zeros=[{"state": {"D": "far"}}, {"state": {"R": "EQ"}}],
                        transition_zeros=[{"variable": "R", "to": r, "when": {"R": "PP"}}
                                          for r in ("DC", "PO", "PP", "PPi")]),
     r"spec.state_zeros\[0, 1\] \+ spec.transition_zeros: the allowed joint state \(R=PP, Q=-,-,-, D=very_close\) "
     r"has no allowed successor: the transition zeros leave R' in \['EQ'\]; Q' any; D' any"),
])
def test_zeros_that_leave_no_path_are_rejected(mutate, message):
    with pytest.raises(QSRKError, match=message):
        ModelSpec.from_dict(_bad(mutate))


def test_parentless_variable_with_every_value_forbidden():
    d = {"name": "p", "variables": [{"name": "A", "labels": ["x", "y"], "parents": []}],
         "observations": [{"name": "g", "metrics": ["m1"], "given": ["A"]}],
         "transition_zeros": [{"variable": "A", "to": "x"}, {"variable": "A", "to": "y"}]}
    with pytest.raises(QSRKError, match=r"transition_zeros\[0, 1\]: every value of A' \['x', 'y'\] is declared "
                                        r"impossible \(no parents\)"):
        ModelSpec.from_dict(d)


def _dead_end_brute_force(spec):
    """Some allowed joint state without an allowed successor, by enumerating every pair of joint states."""
    from qsr_kinematics.spec import state_zero_mask, transition_zero_masks

    masks, allowed = transition_zero_masks(spec), state_zero_mask(spec)
    states = list(itertools.product(*[range(n) for n in spec.sizes]))
    parents = [[spec.index(p) for p in v.parents] for v in spec.variables]
    for z in states:
        if allowed[z] and not any(allowed[z2] and all(masks[v][tuple(z[u] for u in parents[v]) + (z2[v],)]
                                                      for v in range(len(z))) for z2 in states):
            return True
    return False


def test_dead_end_check_matches_brute_force_on_random_zeros():
    """The factored successor count (one einsum) agrees with enumerating K x K pairs, on random zeros."""
    rng = np.random.default_rng(0)
    labels = {"R": ("a", "b", "c"), "Q": ("-", "0", "+"), "D": ("n", "f"), "C": ("p", "q")}
    parents = {"R": ["R", "Q"], "Q": ["Q"], "D": ["D", "Q"], "C": []}  # C: parentless, nobody's parent
    outcomes = {"accepted": 0, "dead end": 0}
    for _ in range(120):
        tz = []
        for name in labels:
            for _ in range(rng.integers(0, 6)):
                when = {p: str(rng.choice(labels[p])) for p in parents[name] if rng.random() < 0.7}
                tz.append({"variable": name, "to": str(rng.choice(labels[name])), "when": when})
        sz = [{"state": {n: str(rng.choice(labels[n])) for n in labels if rng.random() < 0.5} or {"R": "a"}}
              for _ in range(rng.integers(1, 4))]
        d = {"name": "r", "variables": [{"name": n, "labels": list(labels[n]), "parents": parents[n]} for n in labels],
             "observations": [{"name": "g", "metrics": ["m1"], "given": ["R"]}]}
        try:
            ModelSpec.from_dict(dict(d, transition_zeros=tz))
            ModelSpec.from_dict(dict(d, state_zeros=sz))
        except QSRKError:
            continue  # an empty CPT row or every state forbidden on its own: not this test's case
        unchecked = ModelSpec.from_dict(d)  # build the zeros without validation, for the brute force
        object.__setattr__(unchecked, "transition_zeros", tuple(TransitionZero(z["variable"], z["to"], z["when"])
                                                                for z in tz))
        object.__setattr__(unchecked, "state_zeros", tuple(StateZero(z["state"]) for z in sz))
        dead = _dead_end_brute_force(unchecked)
        try:
            ModelSpec.from_dict(dict(d, transition_zeros=tz, state_zeros=sz))
            assert not dead
            outcomes["accepted"] += 1
        except QSRKError as exc:
            assert dead and "has no allowed successor" in str(exc), str(exc)
            outcomes["dead end"] += 1
    assert min(outcomes.values()) >= 5, outcomes  # both kinds of case were exercised
