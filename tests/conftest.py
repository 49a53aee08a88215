import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# No persistent JAX compilation cache in the tests (it would write to the user's ~/.cache): the CLI turns it
# on by default; tests of the cache point it at tmp_path.
os.environ["QSRK_COMPILATION_CACHE"] = "0"
sys.path.insert(0, os.path.dirname(__file__))  # for tests/reference.py
