import numpy as np
import pytest

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import OnlineFilter, engine_for
from qsr_kinematics.model_io import Model
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import independent_hmms, qsrnet


@pytest.mark.parametrize("spec", [qsrnet(), independent_hmms()], ids=lambda s: s.name)
def test_online_equals_batch_filter_and_never_recompiles(spec):
    params = random_params(spec, 3)
    gen = qsrnet()
    _, x, _ = sample(gen, random_params(gen, 3), 6, 15, seed=2)
    x[2, 4] = np.nan
    x[3, 6, 2:] = np.nan
    x[0, 0] = np.nan
    batch = engine_for(spec).filter(params, x)
    f = OnlineFilter(Model(spec, params), num_pairs=6)
    # float32 both ways, in different layouts and orders: with metric spreads of millimetres the per-step
    # normalisers span many orders of magnitude, so marginals agree to about 1e-4, not to the last bit
    tol = 2e-4
    for t in range(15):
        out = f.step(x[:, t])
        for _v, var in enumerate(spec.variables):
            np.testing.assert_allclose(out.marginals[var.name], np.asarray(batch.marginals[var.name])[:, t], atol=tol)
        labels = out.labels["rcc"]
        assert set(labels) <= set(spec.variables[0].labels)
        np.testing.assert_array_equal(labels, np.asarray(spec.variables[0].labels)[
            np.asarray(batch.marginals["R"])[:, t].argmax(-1)])
    # reset starts again from the initial distribution
    f.reset()
    again = f.step(x[:, 0])
    np.testing.assert_allclose(again.marginals["R"], np.asarray(batch.marginals["R"])[:, 0], atol=tol)
    # the step function has fixed shapes: feeding another shape is refused, not recompiled
    with pytest.raises(QSRKError, match="expected shape"):
        f.step(x[:3, 0])


def test_online_bad_arguments():
    spec = qsrnet()
    model = Model(spec, random_params(spec, 0))
    with pytest.raises(QSRKError, match="num_pairs"):
        OnlineFilter(model, 0)
    f = OnlineFilter(model, 2)
    with pytest.raises(QSRKError, match="inf"):
        f.step(np.full((2, 5), np.inf))
