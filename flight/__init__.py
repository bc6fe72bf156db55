"""The mission: links to a vehicle, the mission loop, experiments and the `bopomdp` command.

One BLAS thread: the planner's products are small (n x n by n x 40) and on a 2-core machine
OpenBLAS's worker threads spin against the physics and each other, making them 5-20x slower
and erratic; a fixed thread count also keeps floating-point sums in one order, so the same
seed gives the same flight bit for bit. Set OPENBLAS_NUM_THREADS yourself to override.
This must run before numpy is first imported, hence here.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
