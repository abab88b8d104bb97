"""moms-harness side effects: MuJoCo plant, impulse tests, closed loop, MCAP, Rerun, CLI.

Importing ``harness`` pins BLAS to one thread unless the user set it: the problems here
are small and dense (36-100 states), and OpenBLAS threads contending on 2 cores made
them 10-20x slower (measured: the 1230-design rho sweep took 128 s threaded vs 6.4 s
single-threaded). It must happen before numpy is first imported, and every entry point
(the ``harness`` command, the tests, the benchmarks) imports ``harness`` first; this
is the one place it is done.
"""

import os

#: Environment variables that set the BLAS thread count; an explicit user setting wins.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_var, "1")
