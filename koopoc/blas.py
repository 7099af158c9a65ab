"""BLAS threads: the small per-step and tall-and-thin products koopoc computes run on one.

numpy's and scipy's OpenBLAS start one thread per core and use them for every product above a
small size. koopoc's products gain little from them (a control step's dense algebra of tens to
hundreds of rows, an EDMD regression of tens of thousands of rows and tens of columns), and on a
machine whose cores are busy they stall: threads that must meet at every product wait for cores
the machine gives to other work. Measured: a Gram product of 4-12 ms on one thread took 0.2-3.5 s
with two on a loaded 2-core machine; the cart-pole's re-lifted Koopman MPC in numpy took 127 ms a
step on a busy many-core machine and 19 ms there with OPENBLAS_NUM_THREADS=1. The limit is set
through threadpoolctl on the BLAS libraries loaded at the first call, is process-wide while the
context lasts, and is restored on exit. On an idle many-core machine a much larger regression
(millions of rows, hundreds of columns) would finish sooner threaded.
"""
from __future__ import annotations

__all__ = ["one_blas_thread"]

_controller = None


def one_blas_thread():
    """A context in which BLAS (OpenBLAS, MKL, ...) runs on one thread.

    Entering and leaving it costs about 30 us: wrap a whole closed loop or fit, not each step
    (:func:`koopoc.simulate` runs its loop inside it).

    Returns
    -------
    context manager
        threadpoolctl's limit, restored on exit.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> with kp.one_blas_thread():
    ...     product = np.ones((200, 200)) @ np.ones((200, 200))
    >>> float(product[0, 0])
    200.0
    """
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")
