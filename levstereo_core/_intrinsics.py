"""Two LLVM operations numba does not expose (usable inside kernels only): ``fetch_add``, the atomic behind
``levstereo_core.worksharing`` (re-exported there), and ``prefetch`` (VSH's sweep)."""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["fetch_add", "prefetch"]


def _element_pointer(context, builder, array_type, array, index, index_type):
    arr = context.make_array(array_type)(context, builder, array)
    idx = context.cast(builder, index, index_type, types.intp)
    return cgutils.get_item_pointer(context, builder, array_type, arr, [idx])


@intrinsic
def fetch_add(typingctx, array, index, value):
    """``old = array[index]; array[index] += value`` as one atomic (sequentially consistent) operation on a 1-D
    int64 array; returns ``old``."""
    if not (isinstance(array, types.Array) and array.dtype == types.int64 and array.ndim == 1
            and isinstance(index, types.Integer) and isinstance(value, types.Integer)):
        return None
    signature = types.int64(array, index, value)

    def codegen(context, builder, sig, args):
        ptr = _element_pointer(context, builder, sig.args[0], args[0], args[1], sig.args[1])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        return builder.atomic_rmw("add", ptr, val, "seq_cst")

    return signature, codegen


@intrinsic
def prefetch(typingctx, array, index):
    """A hint to bring the cache line of ``array[index]`` (1-D) into the cache for writing; no effect on results,
    and an out-of-range index is harmless (prefetches never fault)."""
    if not (isinstance(array, types.Array) and array.ndim == 1 and isinstance(index, types.Integer)):
        return None
    signature = types.void(array, index)

    def codegen(context, builder, sig, args):
        ptr = _element_pointer(context, builder, sig.args[0], args[0], args[1], sig.args[1])
        byte_ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32]), "llvm.prefetch.p0i8")
        # rw = 1 (write), locality = 3 (keep in all levels), cache type = 1 (data)
        rw, locality, data = ir.Constant(i32, 1), ir.Constant(i32, 3), ir.Constant(i32, 1)
        builder.call(fn, [builder.bitcast(ptr, byte_ptr), rw, locality, data])
        return context.get_dummy_value()

    return signature, codegen
