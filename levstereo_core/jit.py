"""The one place that decides how hot kernels are compiled.

Every kernel in the core uses ``@kernel`` (or ``@parallel_kernel``): nopython, cached on disk so a fresh
process does not pay the JIT again, and ``nogil`` so ingestion threads and inference overlap.
"""
from __future__ import annotations

import numba

kernel = numba.njit(cache=True, nogil=True)
"""Decorator for a serial hot kernel."""

parallel_kernel = numba.njit(cache=True, nogil=True, parallel=True)
"""Decorator for a kernel that uses ``numba.prange``."""


def kernel_with(**options):
    """A kernel decorator with extra numba options (e.g. ``fastmath=True``), same cache/nogil policy."""
    return numba.njit(cache=True, nogil=True, **options)
