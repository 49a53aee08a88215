"""Every matrix product the library compiles asks for full float32 (Precision.HIGHEST).

On CPU all precisions compute the same, so the only check that can fail here is on the compiled modules:
a fresh process runs each entry point (filter, smoother, Viterbi, log-likelihood, the online step, EM,
gradient fitting, the Student-t / mixture / threshold M-step solvers) under the caller's setting "bfloat16"
with JAX's IR dump on, and every dot_general in every module it compiled must carry HIGHEST. Without
`inference.precision` a GPU would run them as TF32 (3 decimal digits) by default.
"""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent("""
    import jax
    import numpy as np
    from specs import KIND_SPECS, small_dbn

    from qsr_kinematics.inference import engine_for
    from qsr_kinematics.inference.online import OnlineFilter
    from qsr_kinematics.learning.em import EMOptions, array_source, fit_em, prepare_source
    from qsr_kinematics.learning.gradient import GradientOptions, fit_gradient
    from qsr_kinematics.model_io import Model
    from qsr_kinematics.sampling import random_params, sample

    jax.config.update("jax_default_matmul_precision", "bfloat16")  # a caller's setting: ours must override it
    zeros, kinds = small_dbn("full", zeros=True), KIND_SPECS[2]  # exact zeros (support tracked); every kind
    for spec in (zeros, kinds):
        params = random_params(spec, 0)
        _, x, _ = sample(spec, params, 3, 8, seed=1)
        x[0, 2] = np.nan
        engine = engine_for(spec)
        engine.filter(params, x), engine.smooth(params, x)
    engine.viterbi(params, x), engine.log_likelihood(params, x)
    OnlineFilter(Model(kinds, params), num_pairs=3).step(x[:, 0])
    src = array_source(x)
    fit_em(kinds, src, params, EMOptions(max_iters=1, tol=0.0, progress=False))
    fit_gradient(kinds, src, params, GradientOptions(max_iters=2, progress=False), prepare_source(kinds, src))
    print("ran")
""")


def test_every_compiled_matrix_product_is_full_float32(tmp_path):
    dump = tmp_path / "ir"
    env = dict(os.environ, JAX_DUMP_IR_TO=str(dump), JAX_DUMP_IR_MODES="stablehlo", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and "ran" in run.stdout, run.stderr[-3000:]
    modules = sorted(dump.glob("*.mlir"))
    dots = [(m.name, line.strip()) for m in modules for line in m.read_text().splitlines()
            if "stablehlo.dot_general" in line]
    # the engine's modules are there (the filter's factored predict, the emissions, the E-step's products)
    assert len(dots) > 50, (len(modules), len(dots))
    not_highest = [(name, line[:160]) for name, line in dots
                   if not re.search(r"precision = \[HIGHEST, HIGHEST\]", line)]
    assert not not_highest, f"{len(not_highest)} of {len(dots)} products below full float32: {not_highest[:5]}"
