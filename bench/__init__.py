"""visforce-bench: the TDL paper's models under one harness, tracked in MLflow.

OpenMP's idle threads spin (`OMP_WAIT_POLICY=ACTIVE`) unless the environment says otherwise;
it is set here, before torch is imported through this package. Measured by
benchmarks/contention.py on a 2-core CPU: no cost alone, and beside one busy process a
two-thread smoke run slows 3.3x instead of 9.9x with libgomp's default policy (PASSIVE:
3.9x, and 2.9x slower alone).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")
