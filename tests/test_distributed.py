"""`qsrk fit` over two jax.distributed processes on this machine equals the single-process fit
(qsr_kinematics/processes.py, docs/distributed.md)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit
from qsr_kinematics.model_io import load_model
from qsr_kinematics.processes import join_processes
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import load_spec

# One variable Q with 3 labels, seen through m3 alone: the smallest model with transitions (compiles fast).
SPEC = {"name": "qtc-only", "variables": [{"name": "Q", "labels": ["-", "0", "+"], "parents": ["Q"],
                                           "label_column": "qtc"}],
        "observations": [{"name": "speed", "metrics": ["m3"], "given": ["Q"], "covariance": "diag"}]}
SEQUENCES, STEPS, ITERATIONS = 5, 8, 2  # 5 sequences on 2 devices: the padding of an uneven batch is exercised
TIMEOUT = 240  # seconds for both processes: compiling on a loaded 2-core machine is most of it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture()
def problem(tmp_path):
    """(spec path, track table path): SEQUENCES x STEPS metrics of SPEC, 10% missing, no labels."""
    spec_path = tmp_path / "qtc.json"
    spec_path.write_text(json.dumps(SPEC))
    spec = load_spec(str(spec_path))
    _, m, _ = sample(spec, random_params(spec, 0), SEQUENCES, STEPS, seed=1)
    m[np.random.default_rng(2).random(m.shape) < 0.1] = np.nan
    table = pd.DataFrame({"sequence": np.repeat([f"s{b}" for b in range(SEQUENCES)], STEPS),
                          "t": np.tile(np.arange(STEPS, dtype=float), SEQUENCES), "subject": "hand",
                          "object": "cup", "m3": m[:, :, 0].reshape(-1)})
    table.to_csv(tmp_path / "train.csv", index=False)
    return spec_path, tmp_path / "train.csv"


def test_two_process_fit_equals_the_single_process_fit(problem, tmp_path):
    spec_path, tracks = problem
    port = _free_port()
    out = tmp_path / "two.npz"
    # One CPU device per process, whatever the caller's XLA flags say. The two compile without XLA's backend
    # optimisations: that saves about a third of this test's time on a busy 2-core machine, and changes no
    # number beyond the float32 tolerance below.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1", "QSRK_COMPILATION_CACHE": "0",
           "XLA_FLAGS": "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"}
    argv = ["fit", "--spec", str(spec_path), "--tracks", str(tracks), "--out", str(out), "--method", "em",
            "--init", "random", "--max-iters", str(ITERATIONS), "--tol", "0", "--no-progress",
            "--coordinator", f"localhost:{port}", "--num-processes", "2"]
    procs = [subprocess.Popen([sys.executable, "-m", "qsr_kinematics.cli", *argv, "--process-id", str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        # the reference, in this process (one device), while the two run
        single = fit(load_spec(str(spec_path)), str(tracks), method="em", init="random", max_iters=ITERATIONS,
                     tol=0.0, progress=False)
        logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    assert "process 0 of 2" in logs[0] and "process 1 of 2" in logs[1] and "(written by process 0)" in logs[1]
    two = load_model(out)
    assert two.info["sequences"] == SEQUENCES
    for a, b in zip(jax.tree.leaves(two.params), jax.tree.leaves(single.params), strict=True):
        # float32 sums over the batch in another order (two shards of 3 and 2 sequences, padded): a few ulps
        # per iteration; 2 EM iterations keep that far below 1e-4 relative (observed: below 1e-6)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_bad_process_flags_are_refused_before_joining():
    with pytest.raises(QSRKError, match=r"--num-processes, --process-id: expected with --coordinator"):
        join_processes("localhost:1234", None, None)
    with pytest.raises(QSRKError, match=r"--coordinator: expected HOST:PORT .*got 'localhost'"):
        join_processes("localhost", 2, 0)
    with pytest.raises(QSRKError, match=r"--process-id: expected an integer from 0 to 1 \(--num-processes 2\), "
                                        r"got 2"):
        join_processes("localhost:1234", 2, 2)
    assert join_processes(None, None, None) is False


def test_supervised_fit_refuses_the_process_flags(problem, tmp_path, capsys):
    spec_path, tracks = problem
    argv = ["fit", "--spec", str(spec_path), "--tracks", str(tracks), "--out", str(tmp_path / "m.npz"),
            "--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "0"]
    assert main(argv) == 2
    assert "--coordinator applies to --method em (its E-step is split over the processes), got --method " \
           "supervised" in capsys.readouterr().err
