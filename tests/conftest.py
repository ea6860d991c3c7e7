import os
import sys
from pathlib import Path

# One BLAS thread: on a loaded 2-core machine multi-threaded OpenBLAS makes the calibration
# solvers' SVDs many times slower (set before anything imports numpy).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


# tests/harness.py is a helper module shared by the integration tests.
sys.path.insert(0, str(Path(__file__).resolve().parent))
