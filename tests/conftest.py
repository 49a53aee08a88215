import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# No persistent JAX compilation cache in the tests (it would write to the user's ~/.cache): the CLI turns it
# on by default; tests of the cache point it at tmp_path.
os.environ["QSRK_COMPILATION_CACHE"] = "0"
sys.path.insert(0, os.path.dirname(__file__))  # for tests/reference.py

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. One process compiles thousands of programs over
    the suite (every spec, shape and pass); keeping them all exhausted the process's memory mappings and
    crashed XLA inside a later compile (seen twice, segfaults in backend_compile_and_load)."""
    yield
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
