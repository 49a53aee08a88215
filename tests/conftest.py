import atexit
import os
import shutil
import sys
import tempfile

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# One persistent JAX compilation cache per test run, in a fresh temporary folder (never the user's ~/.cache):
# the pytest-xdist workers and the CLI subprocesses the tests start compile many of the same programs, and
# each module's `clear_caches` below would otherwise make later modules compile them again. The process that
# creates the folder (pytest's main process; workers inherit the variable) deletes it at exit. Tests of the
# cache itself point it at their tmp_path.
if not os.environ.get("QSRK_TEST_RUN_CACHE"):
    os.environ["QSRK_TEST_RUN_CACHE"] = tempfile.mkdtemp(prefix="qsrk-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["QSRK_TEST_RUN_CACHE"], ignore_errors=True)
os.environ["QSRK_COMPILATION_CACHE"] = os.environ["QSRK_TEST_RUN_CACHE"]
sys.path.insert(0, os.path.dirname(__file__))  # for tests/reference.py

import pytest  # noqa: E402

from qsr_kinematics.compile_cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. One process compiles thousands of programs over
    the suite (every spec, shape and pass); keeping them all exhausted the process's memory mappings and
    crashed XLA inside a later compile (seen twice, segfaults in backend_compile_and_load)."""
    yield
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
