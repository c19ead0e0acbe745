"""Recycled output buffers for the hallucination stage (avoids page faults on multi-megabyte outputs)."""
from __future__ import annotations

import sys
import threading

import numpy as np

__all__ = ["BufferPool", "OUTPUT_POOL"]


class BufferPool:
    """Recycles large output buffers (BTH merged streams, VSH stacks) once no array refers to them any more.

    A fresh multi-megabyte ``np.empty`` is served by new zero pages from the kernel (glibc returns freed large
    blocks to the OS), and the first write to each page faults: ~2 000 faults per BTH stereo pair (~7 000 for two
    12×480×640 VSH stacks), costing about as long as the copies themselves. Buffers handed out here are only reused when CPython's reference count shows that no
    view of them is alive (the returned arrays are views whose ``base`` is the pooled buffer), so callers may
    keep outputs as long as they like; the pool then simply allocates more (up to ``max_buffers`` are kept).
    """

    def __init__(self, max_buffers: int = 24):
        self._buffers: list[np.ndarray] = []
        self._max = max_buffers
        self._lock = threading.Lock()

    def array(self, shape, dtype) -> np.ndarray:
        """An uninitialised C-contiguous array of ``shape`` and ``dtype`` (a view of a pooled buffer if large)."""
        dtype = np.dtype(dtype)
        shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if nbytes < (1 << 20):  # small arrays come from the heap without page faults
            return np.empty(shape, dtype=dtype)
        with self._lock:
            free = self._free_indices()
            fitting = [i for i in free if self._buffers[i].nbytes >= nbytes]
            if fitting:
                buf = self._buffers[min(fitting, key=lambda i: self._buffers[i].nbytes)]
            else:
                buf = np.empty(nbytes + (nbytes >> 4), dtype=np.uint8)  # a little headroom for growing counts
                if len(self._buffers) >= self._max:
                    if not free:
                        return buf[:nbytes].view(dtype).reshape(shape)
                    self._buffers.pop(min(free, key=lambda i: self._buffers[i].nbytes))
                self._buffers.append(buf)
            return buf[:nbytes].view(dtype).reshape(shape)

    def _free_indices(self) -> list[int]:
        # a buffer is referenced by the list and by getrefcount's argument (2) when no view of it is alive
        buffers = self._buffers
        return [i for i in range(len(buffers)) if sys.getrefcount(buffers[i]) == 2]


OUTPUT_POOL = BufferPool()
