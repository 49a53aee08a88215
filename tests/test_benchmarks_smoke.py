"""Each benchmark runs end to end at a smoke size and ends with one JSON object (the full sizes are not CI's)."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

BENCH = pathlib.Path(__file__).parent.parent / "benchmarks"


@pytest.mark.parametrize("script,args,key", [
    ("inference.py", ["--batch", "4", "--steps", "20", "--repeats", "1"], "filter_speedup_vs_dynamax"),
    ("em.py", ["--batch", "4", "--steps", "20"], "em_speedup_vs_dynamax"),
    ("qsrlib_speed.py", ["--frames", "200", "--repeat", "1"], None),
    ("qsrlib_cli.py", ["--frames", "200", "--repeat", "1"], "slowest_s"),
    ("startup.py", ["--repeat", "1"], None),
    ("perception.py", ["--frames", "4", "--width", "320", "--height", "240"], "metrics_fps"),
])
def test_benchmark_smoke(script, args, key):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(BENCH.parent))
    out = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, env=env,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    if key is not None:
        assert result[key] > 0
    if script == "inference.py":
        assert result["loglik_match"] is True
