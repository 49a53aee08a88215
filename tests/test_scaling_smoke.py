"""benchmarks/scaling.py: its dense peer is the same model as the engine's, and its parts run (smoke sizes)."""

import json

import numpy as np
import pytest
from reference import dense_model
from specs import scaling_benchmark

from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, qsrnet

scaling = scaling_benchmark()


def _small_four_variable_spec():
    variables = (Variable("R", ("DC", "PO", "PP"), ("R", "Q", "C")), Variable("Q", ("-", "0", "+"), ("Q",)),
                 Variable("D", ("near", "far"), ("D", "Q")), Variable("C", ("free", "hold"), ("C", "R")))
    return ModelSpec("four", variables, (ObservationGroup("m", ("m1", "m2"), ("R", "Q", "D", "C"), "full"),),
                     initial="joint")


@pytest.mark.parametrize("spec", [qsrnet(rcc_labels=("DC", "PO"), qtc_labels=("-,-,-", "0,0,0", "+,+,+"),
                                         qdc_labels=("close", "far")), _small_four_variable_spec()],
                         ids=["three", "four"])
def test_dense_transition_is_the_brute_force_product(spec):
    params = random_params(spec, seed=3)
    _, _, trans = dense_model(spec, params)
    np.testing.assert_allclose(scaling.dense_transition(spec, params), trans, rtol=1e-6, atol=1e-7)


def test_dynamax_peer_scores_a_four_variable_spec_like_the_engine():
    import jax

    from qsr_kinematics.inference import engine_for

    assert scaling.build_spec("contact").num_states == 2025 and scaling.build_spec("rcc8-qtcc").num_states == 3240
    spec = _small_four_variable_spec()
    params, metrics = scaling._data(spec, 3, 20, 0.0)
    hmm, dparams, _ = scaling.dynamax_peer(spec, params)
    theirs = np.asarray(jax.vmap(lambda e: hmm.filter(dparams, e).marginal_loglik)(metrics))
    ours = np.asarray(engine_for(spec).log_likelihood(params, metrics))
    np.testing.assert_allclose(ours, theirs, rtol=1e-4)


def test_parts_run_and_plot(tmp_path, capsys):
    assert scaling.main(["length", "--smoke"]) == 0
    assert scaling.main(["batch", "--smoke"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 + 1 and all(" ms " in line for line in lines), lines
    assert "loglik finite=True" in lines[0]
    job = {"part": "size", "spec": "qsrnet", "engine": "ours", "op": "filter", "batch": 1, "steps": 64,
           "missing": 0.0, "repeats": 1}
    rows = [scaling.run_job(job, 60, in_process=True), scaling.run_job(job, 60, in_process=True),
            scaling.run_job({**job, "spec": "nope"}, 60, in_process=False)]  # a failing worker is recorded
    assert rows[0]["status"] == "ok" and rows[2]["status"].startswith("failed")
    results = tmp_path / "r.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    written = scaling.plot(str(results), str(tmp_path / "img"))
    assert [p.name for p in written] == ["scaling_size.png"] and written[0].stat().st_size > 1000
