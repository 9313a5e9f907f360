"""Process settings of the command line, imported before anything else (numpy included).

* One BLAS thread: the products BLAS does in a command are small (fit-init's and the
  key-frame re-fits' ``J^T W J`` of a few thousand x 39; the tracker's 39 x 39 solves), where
  OpenBLAS's threads only spin against the video reader thread on a 2-core machine. Measured
  on the bench walk's 18 re-fits (fit_pose alone, same inputs): 12.1 -> 4.4 s. A value the
  user set is kept.
* :data:`T0`: when the process started importing mvtrack (the start-up split of ``track``).
"""

from __future__ import annotations

import os
import time

T0 = time.perf_counter()
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
