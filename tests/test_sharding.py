"""Inference over several devices: inputs split on the batch axis give the one-device answer, split the same
way (inference/devices.py), and `pipeline.predict` (qsrk filter|smooth|viterbi) splits its batch by itself.

Two host CPU devices stand in for GPUs (`--xla_force_host_platform_device_count=2`, set before jax starts, so in
a subprocess); the one-device answers are computed in this process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
from specs import ALL_SMALL

from qsr_kinematics.inference import engine_for, filter, log_likelihood, smooth, viterbi
from qsr_kinematics.model_io import Model
from qsr_kinematics.pipeline import predict, sample_tracks
from qsr_kinematics.sampling import random_params, sample

ROOT = str(Path(__file__).resolve().parents[1])
LENGTHS = [12, 5, 12, 1, 9]  # five sequences: padded to six for two devices


def _data():
    spec = ALL_SMALL[0]
    params = random_params(spec, 0)
    _, x, _ = sample(spec, params, len(LENGTHS), 12, seed=1)
    x[np.random.default_rng(0).random(x.shape) < 0.2] = np.nan
    return spec, params, x, np.array(LENGTHS, np.int32)


SCRIPT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, "tests")
    import jax, numpy as np, pandas as pd
    from test_sharding import _data
    from qsr_kinematics.inference import engine_for, filter, log_likelihood, smooth, viterbi
    from qsr_kinematics.inference.devices import batch_mesh, batch_sharding, pad_batch, place
    from qsr_kinematics.model_io import Model
    from qsr_kinematics.pipeline import predict, sample_tracks
    spec, params, x, lengths = _data()
    engine = engine_for(spec)
    mesh = batch_mesh()
    xp, lp, _, _ = pad_batch(x, lengths, None, mesh.size)
    xs, ls = (place(a, batch_sharding(mesh)) for a in (xp, lp))
    out = {"devices": jax.device_count()}
    for name, f in (("filter", filter), ("smooth", smooth)):
        res = f(engine, params, xs, ls)
        leaf = res.marginals[spec.variables[0].name]
        out[name] = {k: np.asarray(v)[:len(lengths)].tolist() for k, v in res.marginals.items()}
        out[name + "_split"] = [len(leaf.sharding.device_set), leaf.addressable_shards[0].data.shape[0]]
    out["viterbi"] = np.asarray(viterbi(engine, params, xs, ls).states)[:len(lengths)].tolist()
    out["loglik"] = np.asarray(log_likelihood(engine, params, xs, ls))[:len(lengths)].tolist()
    tracks = sample_tracks(Model(spec, params), 5, 7, seed=3)
    for mode in ("filter", "viterbi"):
        predict(Model(spec, params), tracks, mode).to_parquet(sys.argv[1] + f"/{mode}.parquet")
    print(json.dumps(out))
""")


def test_two_devices_give_the_one_device_answers_split_on_the_batch_axis(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([ROOT, str(Path(ROOT) / "tests")]))
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["devices"] == 2
    spec, params, x, lengths = _data()
    engine = engine_for(spec)
    for name, f in (("filter", filter), ("smooth", smooth)):
        assert got[name + "_split"] == [2, 3]  # the outputs stay split: three sequences on each device
        one = f(engine, params, x, lengths).marginals
        for k, v in one.items():
            np.testing.assert_allclose(np.asarray(got[name][k]), np.asarray(v), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(got["viterbi"]), np.asarray(viterbi(engine, params, x, lengths).states))
    np.testing.assert_allclose(got["loglik"], np.asarray(log_likelihood(engine, params, x, lengths)), rtol=1e-5)
    # pipeline.predict pads and splits the batch itself and cuts the padding off again
    tracks = sample_tracks(Model(spec, params), 5, 7, seed=3)
    for mode in ("filter", "viterbi"):
        two = pd.read_parquet(tmp_path / f"{mode}.parquet")
        one = predict(Model(spec, params), tracks, mode)
        label_cols = [c for c in one.columns if not c.startswith("p(")]
        pd.testing.assert_frame_equal(two[label_cols], one[label_cols])
        prob_cols = [c for c in one.columns if c.startswith("p(")]
        np.testing.assert_allclose(two[prob_cols].to_numpy(), one[prob_cols].to_numpy(), rtol=1e-5, atol=1e-6)
