"""One compute thread per process for the numerical core.

The fusion solver and the uncertainty scorer factorise many small matrices (tens to a few hundred
rows). Threading them only adds hand-offs, and on a busy machine the threads of BLAS and torch
contend with everything else: a batched 81x81 Cholesky went from 0.5 ms on one thread to 2.4 ms
on two, a triangular solve from 0.3 ms to 27 ms (2 cores, load 2). So every entry point (the
``activemocap`` command, the planner worker, the test session) runs the numerics on one thread,
and experiments parallelise over processes instead (``--jobs``).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class NumericThreads:
    """What :func:`limit_numeric_threads` changed; :meth:`restore` undoes it."""

    blas_limiter: object
    previous_torch_threads: int | None
    variables_set: tuple[str, ...]

    def restore(self) -> None:
        self.blas_limiter.restore_original_limits()
        if self.previous_torch_threads is not None and "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(self.previous_torch_threads)
        for name in self.variables_set:
            os.environ.pop(name, None)


def limit_numeric_threads(threads: int = 1) -> NumericThreads:
    """Limit BLAS (already loaded or not) and torch to ``threads`` intra-op threads in this process.

    Libraries loaded later read the thread variables (set here only where the user has not set
    them); those already loaded are limited through threadpoolctl and ``torch.set_num_threads``.
    """
    from threadpoolctl import threadpool_limits

    variables_set = tuple(name for name in _THREAD_VARIABLES if name not in os.environ)
    for name in variables_set:
        os.environ[name] = str(threads)
    limiter = threadpool_limits(limits=threads)
    previous = None
    torch = sys.modules.get("torch")
    if torch is not None:
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
    return NumericThreads(limiter, previous, variables_set)
