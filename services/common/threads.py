"""How many threads a service's numeric libraries may start (``ZENRL_BLAS_THREADS``)."""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def limit_blas_threads(threads: int) -> threadpool_limits:
    """Cap the BLAS pools (numpy's OpenBLAS and scipy's own) at ``threads``; 0 leaves them as
    the libraries set them. The cap is process-wide, as the pools are, and holds until the
    returned limiter restores it: a service keeps it for its life; a ``with`` block (a
    benchmark) only for the block."""
    if threads < 0:
        raise ValueError(f"BLAS threads must be 0 (the library's default) or more, not {threads}")
    # A cap reaches only the libraries loaded when it is set, and scipy (REPS's optimiser)
    # brings a second OpenBLAS that a job may load later: load it now.
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    return threadpool_limits(limits=threads or None, user_api="blas")
