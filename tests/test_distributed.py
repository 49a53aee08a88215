"""A fit over two jax.distributed processes on this machine equals the single-process fit (docs/distributed.md)."""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
from distributed_fit import as_arrays, fit, problem

SCRIPT = Path(__file__).parent / "distributed_fit.py"
TIMEOUT = 240  # seconds for both processes: compiling on a loaded 2-core machine is most of it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_process_em_fit_equals_the_single_process_fit(tmp_path):
    port = _free_port()
    outs = [tmp_path / f"process{i}.npz" for i in range(2)]
    spec, metrics, init = problem()
    with open(tmp_path / "problem.pkl", "wb") as f:
        pickle.dump((spec, metrics, init), f)
    # One CPU device per process, whatever the caller's XLA flags say. The two compile without XLA's backend
    # optimisations: that saves about a third of this test's time on a busy 2-core machine, and changes no
    # number beyond the float32 tolerance below (the two processes run the same program, so agree exactly).
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1",
           "XLA_FLAGS": "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"}
    procs = [subprocess.Popen([sys.executable, str(SCRIPT), str(i), "2", str(port), str(out),
                               str(tmp_path / "problem.pkl")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i, out in enumerate(outs)]
    try:
        single = as_arrays(*fit(spec, metrics, init))  # the reference, in this process, while the two run
        logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    first, second = (dict(np.load(o)) for o in outs)
    assert first.pop("devices") == second.pop("devices") == 2
    for name in single:
        # both processes hold the same all-reduced statistics, so the same parameters, bit for bit
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
        # against one process: float32 sums over the batch in another order (two shards of 3 and 2 sequences,
        # padded), a few ulps per step; 2 EM iterations keep that far below 1e-4 relative
        np.testing.assert_allclose(first[name], single[name], rtol=1e-4, atol=1e-6, err_msg=name)
