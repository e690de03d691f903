"""One BLAS thread for the small linear algebra of a run.

Building a scenario, the simulation loop and evaluating a run multiply, factor and
exponentiate matrices of a few rows: the leader's matrix exponentials (2n x 2n), the
design's n x n eigenproblems, the true H's products per record. OpenBLAS's threads cost
there and never pay, and on a busy machine they cost very much: a call then waits for a
thread the machine does not schedule. With the other core of this 2-core machine busy, the
720 exponentials of the paper's orbit took 5.6 s with two BLAS threads and 0.06 s with
one, and the paper's scenario build 5.8 s against 0.08 s (the same 0.03 s either way on an
idle machine).
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits

#: A decorator and a context manager: inside, every BLAS library loaded at the time of the
#: call uses one thread (threadpoolctl's cached controller, renewed once a module has been
#: imported since), and afterwards what it used before.
one_blas_thread = threadpool_limits.wrap(limits=1, user_api="blas")
