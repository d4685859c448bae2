"""visforce-bench: the TDL paper's models under one harness, tracked in MLflow.

Idle OpenMP threads sleep instead of spinning (set before torch is imported through this
package; a value already in the environment wins): beside another busy process, spinning
threads steal each other's cores and a run slows several-fold
(benchmarks/contention.py measures it).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
