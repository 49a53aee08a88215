"""User-given parameters are checked against the spec: declared zeros must be exactly 0 where they apply."""

import numpy as np
import pytest
from specs import small_dbn

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit
from qsr_kinematics.learning.em import Chunk, EMOptions, array_source, fit_em
from qsr_kinematics.learning.supervised import fit_supervised
from qsr_kinematics.model_io import Model
from qsr_kinematics.params import initial_zero_masks, state_zero_mask, transition_zero_masks, validate_params
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, ObservationGroup, StateZero, Variable

# small_dbn(zeros=True): transition zero P(R' = PP | R = DC) = 0, state zero (R = PP, D = far)


def _moved_mass(table, src, dst, amount=0.01):
    t = np.array(table, dtype=np.float32)
    t[src] -= amount
    t[dst] += amount
    return t


def test_mass_on_a_declared_transition_zero_is_rejected():
    spec = small_dbn(zeros=True)
    params = random_params(spec, 0)
    t = _moved_mass(params.transitions[0], (0, 1, 0), (0, 1, 2))  # R: row (R=DC, Q=0), value PP
    bad = params._replace(transitions=(t,) + params.transitions[1:])
    message = r"params.transitions\[R\]: P\(R' = PP \| R=DC, Q=0\) = 0.01 on a declared transition zero; " \
              r"expected exactly 0"
    with pytest.raises(QSRKError, match=message):
        validate_params(spec, bad)
    with pytest.raises(QSRKError, match=message.replace("params", "model.params", 1)):
        Model(spec, bad)
    with pytest.raises(QSRKError, match=r"init.transitions\[R\]: P\(R' = PP \| R=DC, Q=0\)"):
        labels, m, _ = sample(spec, params, 2, 5, seed=0)
        fit(spec, Chunk(m, np.full(2, 5, np.int32), labels), method="em", init=bad, max_iters=1,
                  progress=False)
    with pytest.raises(QSRKError, match=r"params.transitions\[R\]: P\(R' = PP \| R=DC, Q=0\)"):
        sample(spec, bad, 2, 5)


def test_initial_mass_on_a_state_zero_is_rejected():
    spec = small_dbn(zeros=True)
    params = random_params(spec, 0)
    init = _moved_mass(params.initial[0], (0, 0, 0), (2, 1, 1))  # (R=PP, Q=0, D=far) is a state zero
    with pytest.raises(QSRKError, match=r"params.initial\[0\]: p\(R=PP, Q=0, D=far\) = 0.01 at a state the "
                                        r"spec's state_zeros forbid; expected exactly 0"):
        validate_params(spec, params._replace(initial=(init,)))
    # independent initial tables: a value every joint state of which is forbidden must have probability 0
    ind = ModelSpec("ind", (Variable("R", ("DC", "PO", "PP"), ("R",), "rcc"), Variable("D", ("near", "far"), ("D",),
                                                                                        "qdc")),
                    (ObservationGroup("g", ("m1", "m2"), ("R", "D")),), initial="independent",
                    state_zeros=(StateZero({"R": "PP"}),))
    p = random_params(ind, 0)
    assert p.initial[0][2] == 0 and p.initial[1].min() > 0  # random_params honours it
    r = np.array([0.5, 0.4, 0.1], np.float32)
    with pytest.raises(QSRKError, match=r"params.initial\[0\]: p\(R=PP\) = 0.1 at a state the spec's state_zeros "
                                        "forbid"):
        validate_params(ind, p._replace(initial=(r,) + p.initial[1:]))


def test_every_fit_writes_exact_zeros_where_the_spec_declares_them():
    """random_params, counting and EM fits pass validate_params on a spec with both kinds of zero (the gradient
    fit: tests/test_gradient.py)."""
    spec = small_dbn(zeros=True)
    truth = random_params(spec, 0)
    labels, m, _ = sample(spec, truth, 8, 12, seed=1)
    lengths = np.full(8, 12, np.int32)
    fitted = {"random": truth, "supervised": fit_supervised(spec, labels, m, lengths)[0]}
    src = array_source(m, lengths, None)
    fitted["em"] = fit_em(spec, src, random_params(spec, 2), EMOptions(max_iters=3, progress=False))[0]
    tmask, imask = transition_zero_masks(spec)[0], initial_zero_masks(spec)[0]
    assert (tmask == 0).sum() == 3 and (imask == 0).sum() == 3 and (state_zero_mask(spec) == imask).all()
    for name, params in fitted.items():
        validate_params(spec, params, name)
        assert np.all(np.asarray(params.transitions[0])[tmask == 0] == 0), name
        assert np.all(np.asarray(params.initial[0])[imask == 0] == 0), name


def test_every_inference_call_refuses_params_of_another_shape_naming_the_array():
    """A Params whose arrays do not fit the spec fails in every inference path (the public functions, the
    engine's methods, the online filter, under jit too) with the array's name and both shapes, where it gave
    reshape / einsum errors."""
    import jax

    from qsr_kinematics.inference import engine_for, online_init, online_step
    from qsr_kinematics.params import check_param_shapes

    spec = small_dbn()
    good = random_params(spec, 0)
    _, x, _ = sample(spec, good, 2, 6, seed=0)
    engine = engine_for(spec)
    group = good.observations[0]
    wrong = {
        "transitions": (good._replace(transitions=(good.transitions[0][:-1],) + good.transitions[1:]),
                        f"params.transitions[{spec.variables[0].name}]: expected shape"),
        "mean": (good._replace(observations=(group._replace(mean=group.mean[..., :-1]),) + good.observations[1:]),
                 f"params.observations[{spec.observations[0].name}].mean: expected shape"),
        "groups": (good._replace(observations=good.observations + good.observations[:1]),
                   "params.observations: expected"),
    }
    calls = {
        "log_likelihood": lambda p: engine.log_likelihood(p, x),
        "filter": lambda p: engine.filter(p, x),
        "filter_joint": lambda p: engine.filter_joint(p, x),
        "smooth": lambda p: engine.smooth(p, x),
        "viterbi": lambda p: engine.viterbi(p, x),
        "jit": jax.jit(lambda p: engine.log_likelihood(p, x)),
        "online": lambda p: online_step(engine, p, online_init(engine, good, 2), x[:, 0]),
    }
    for label, (params, message) in wrong.items():
        for name, call in calls.items():
            try:
                call(params)
            except QSRKError as e:
                assert message in str(e), (label, name, str(e))
            else:
                pytest.fail(f"{name} with a wrong {label}: no QSRKError")
        with pytest.raises(QSRKError, match="expected shape|expected"):
            validate_params(spec, params)
    check_param_shapes(spec, good)  # the right shapes pass, as every call above does with them
    for call in calls.values():
        jax.block_until_ready(call(good))
