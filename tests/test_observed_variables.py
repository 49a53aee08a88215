"""Observed variables: a discrete data column (e.g. seen / carried) that observation groups condition on."""

import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import OnlineFilter, engine_for
from qsr_kinematics.learning import fit
from qsr_kinematics.pipeline import predict
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable


def _spec():
    return ModelSpec("seen-carried", (
        Variable("R", ("DC", "PO"), ("R",), "rcc"),
        Variable("V", ("seen", "carried"), (), "visibility", observed=True)),
        (ObservationGroup("m", ("m1",), ("R", "V"), "diag"),))


def _table(seed=0, n_seq=6, steps=60):
    """R switches rarely; m1 ~ N(0.3 R-offset, 0.02) when seen and N(., 0.2) when carried."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_seq):
        r = 0
        for k in range(steps):
            if rng.random() < 0.08:
                r = 1 - r
            carried = rng.random() < 0.4
            m1 = (0.3 if r == 0 else 0.0) + rng.normal(0, 0.2 if carried else 0.02)
            rows.append({"sequence": f"s{s}", "t": 0.25 * k, "subject": "a", "object": "b", "m1": m1,
                         "rcc": ("DC", "PO")[r], "visibility": "carried" if carried else "seen"})
    return pd.DataFrame(rows)


def test_groups_get_parameters_per_observed_value_and_inference_clamps_it():
    spec = _spec()
    train = _table(0)
    model = fit(spec, train)
    sd = np.sqrt(np.asarray(model.params.observations[0].cov))[..., 0]  # [R, V]
    assert np.all(sd[:, 1] > 5 * sd[:, 0])  # carried steps learned their own, wider noise
    assert spec == ModelSpec.from_json(spec.to_json())
    test = _table(1)
    pred = predict(model, test, "filter")
    np.testing.assert_array_equal(pred["visibility"], test["visibility"])  # clamped to the data
    # the clamp is exactly conditioning: the filter equals the one of a model told V by evidence
    engine = engine_for(spec)
    from qsr_kinematics.pipeline import observed_batch

    batch, clamp = observed_batch(spec, test)
    free = engine.filter(model.params, batch.metrics, batch.lengths).marginals["R"]
    clamped = engine.filter(model.params, batch.metrics, batch.lengths, clamp).marginals["R"]
    assert not np.allclose(np.asarray(free), np.asarray(clamped))
    online = OnlineFilter(model, 1)
    first = batch.metrics[0, :5]
    for k in range(5):
        out = online.step(first[k][None], observed={"visibility": [spec.variables[1].labels[clamp[0, k, 1]]]})
    np.testing.assert_allclose(out.marginals["R"][0], np.asarray(clamped)[0, 4], atol=1e-5)


def test_an_observed_column_must_be_given_everywhere():
    spec = _spec()
    model = fit(spec, _table(0))
    test = _table(1)
    with pytest.raises(QSRKError, match="missing column 'visibility'"):
        predict(model, test.drop(columns=["visibility"]))
    test.loc[3, "visibility"] = ""
    with pytest.raises(QSRKError, match="row 4: the observed variable V needs a value"):
        predict(model, test)
    with pytest.raises(QSRKError, match="expected 'visibility'"):
        OnlineFilter(model, 1).step(np.zeros((1, 1)))
    with pytest.raises(QSRKError, match="an observed variable reads its values from a column"):
        Variable("V", ("a", "b"), (), None, observed=True) and ModelSpec(
            "x", (Variable("V", ("a", "b"), (), None, observed=True),), (ObservationGroup("m", ("m1",), ("V",)),))
